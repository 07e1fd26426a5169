import asyncio

from robotap import messages as m
from robotap import topics
from robotap.actors.base import Actor, ActorContext
from robotap.actors.supervisor import RestartPolicy, Supervisor
from robotap.bus import FakeBus
from robotap.clock import FakeClock


class Flaky(Actor):
    outputs = (topics.EVENTS,)

    def __init__(self, name, ctx, fail_times):
        super().__init__(name, ctx)
        self.fail_times = fail_times
        self.runs = 0
        self.stops = 0

    async def run(self):
        self.runs += 1
        if self.runs <= self.fail_times:
            raise RuntimeError(f"boom {self.runs}")

    async def on_stop(self):
        self.stops += 1


async def run_supervised(fail_times, policy):
    bus, clock = FakeBus(), FakeClock()
    ctx = ActorContext(bus, clock)
    actor = Flaky("flaky", ctx, fail_times)
    sup = Supervisor(bus, clock, [actor], policy)
    task = asyncio.create_task(sup.run())
    for _ in range(50):
        await clock.advance(100_000_000)
        if task.done():
            break
    return await asyncio.wait_for(task, 1), sup, actor, bus


async def test_crashing_actor_is_restarted_within_budget():
    reason, sup, actor, bus = await run_supervised(2, RestartPolicy(max_restarts=3, backoff_s=0.1))
    assert actor.runs == 3 and actor.stops == 3
    assert sup.restarts() == {"flaky": 2}
    assert bus.sent(topics.PROTECTIVE_STOP) == []
    assert [e.kind for e in bus.sent(topics.EVENTS)] == ["restart", "restart"]
    assert reason == "all actors finished"


async def test_exhausted_restart_budget_raises_protective_stop_and_ends_run():
    reason, sup, actor, bus = await run_supervised(10, RestartPolicy(max_restarts=2, backoff_s=0.1))
    assert actor.runs == 3  # first run + 2 restarts
    [stop] = bus.sent(topics.PROTECTIVE_STOP)
    assert stop.engaged and "flaky failed 3 times" in stop.reason and "boom 3" in stop.reason
    assert "exhausted" in reason


class Ticker(Actor):
    outputs = (topics.EVENTS,)

    async def run(self):
        self.seen = []
        async for i in self.ticks(100_000_000):
            self.seen.append(self.clock.now_ns())
            if i == 4:
                return


async def test_ticks_follow_the_fake_clock_without_drift():
    bus, clock = FakeBus(), FakeClock(start_ns=1_000)
    actor = Ticker("ticker", ActorContext(bus, clock))
    task = asyncio.create_task(actor.run())
    for _ in range(5):
        await clock.advance(100_000_000)
    await asyncio.wait_for(task, 1)
    assert actor.seen == [1_000 + k * 100_000_000 for k in range(1, 6)]
    assert actor.tick_stats.overruns == 0


async def test_late_ticks_skip_ahead_and_count_overruns():
    bus, clock = FakeBus(), FakeClock()
    actor = Ticker("ticker", ActorContext(bus, clock))
    task = asyncio.create_task(actor.run())
    await clock.advance(100_000_000)
    clock._now += 350_000_000  # the loop was blocked for 3.5 periods
    for _ in range(6):
        await clock.advance(100_000_000)
    await asyncio.wait_for(task, 1)
    assert actor.tick_stats.overruns == 1
    # One late tick at 450 ms, then back on the original 100 ms grid: no burst of the
    # three missed ticks.
    ms = [t // 1_000_000 for t in actor.seen]
    assert ms == [100, 450, 500, 600, 700]


async def test_heartbeats_name_each_running_actor_and_stop_with_the_run():
    bus, clock = FakeBus(), FakeClock()
    ctx = ActorContext(bus, clock)

    class Idle(Actor):  # waiting for input that never comes: idle, not hung
        inputs = (topics.TRACKS,)

        async def run(self):
            async for _ in self.subscribe(topics.TRACKS):
                pass

    sup = Supervisor(bus, clock, [Idle("a", ctx), Idle("b", ctx)], RestartPolicy(heartbeat_s=0.5))
    task = asyncio.create_task(sup.run(duration_s=2.0))
    for _ in range(30):
        await clock.advance(100_000_000)
    assert await asyncio.wait_for(task, 1) == "duration 2 s reached"
    beats = bus.sent(topics.HEARTBEAT)
    assert {b.actor for b in beats} == {"a", "b"}
    assert 8 <= len(beats) <= 12  # 2 actors x ~5 beats in 2 s


async def test_an_actor_hung_outside_the_framework_goes_silent_and_beats_again_when_back():
    bus, clock = FakeBus(), FakeClock()
    ctx = ActorContext(bus, clock)
    release = asyncio.Event()

    class Stuck(Actor):  # a driver call that does not return, then does
        async def run(self):
            async for _ in self.ticks(100_000_000):
                if self.clock.now_ns() >= 1_000_000_000 and not release.is_set():
                    await release.wait()

    sup = Supervisor(bus, clock, [Stuck("stuck", ctx)], RestartPolicy(heartbeat_s=0.5))
    task = asyncio.create_task(sup.run(duration_s=5.0))
    for _ in range(30):
        await clock.advance(100_000_000)
    stamps = [b.stamp_ns // 1_000_000 for b in bus.sent(topics.HEARTBEAT)]
    # Beats every 0.5 s while it ticks; stuck from 1.0 s, it gets at most the one beat that
    # its last tick earned, then nothing for the 2 s it stays stuck.
    assert stamps[:3] == [0, 500, 1000] and max(stamps) <= 1500, stamps
    release.set()
    for _ in range(20):
        await clock.advance(100_000_000)
    await asyncio.wait_for(task, 1)
    beats = bus.sent(topics.HEARTBEAT)
    assert len(beats) > 3 and beats[-1].stamp_ns > 3_000_000_000
    progress = [b.progress for b in beats]
    assert progress == sorted(progress) and progress[-1] > progress[2]


async def test_actor_may_only_publish_declared_outputs():
    bus, clock = FakeBus(), FakeClock()
    actor = Ticker("t", ActorContext(bus, clock))
    try:
        actor.publish(topics.ARM_COMMAND, m.VelocityCommand(stamp_ns=0, twist=[0, 0, 0, 0]))
    except ValueError as exc:
        assert "arm/command" in str(exc)
    else:
        raise AssertionError("undeclared output was accepted")


async def test_sigusr1_to_the_process_is_the_local_protective_stop_release():
    import os
    import signal

    bus, clock = FakeBus(), FakeClock()
    release = asyncio.Event()
    sup = Supervisor(bus, clock, [], RestartPolicy())
    sup.install_signal_handlers(release_stop=release)
    try:
        os.kill(os.getpid(), signal.SIGUSR1)
        await asyncio.wait_for(release.wait(), 2.0)
    finally:
        sup.remove_signal_handlers()
    assert release.is_set()


class Listener(Actor):
    """Waits on its input; the first time, the input is closed under it."""

    inputs = (topics.TRACKS,)
    outputs = (topics.EVENTS,)

    def __init__(self, name, ctx):
        super().__init__(name, ctx)
        self.runs = 0

    async def run(self):
        self.runs += 1
        sub = self.subscribe(topics.TRACKS)
        if self.runs == 1:
            self.bus.unsubscribe(sub)
        await sub.recv()


async def test_an_actor_whose_input_is_closed_under_it_fails_and_is_restarted():
    # A closed subscription used to raise CancelledError, which the supervisor took for the
    # run shutting down: the actor ended silently and was never restarted.
    bus, clock = FakeBus(), FakeClock()
    actor = Listener("listener", ActorContext(bus, clock))
    sup = Supervisor(bus, clock, [actor], RestartPolicy(max_restarts=3, backoff_s=0.1))
    task = asyncio.create_task(sup.run())
    for _ in range(10):
        await clock.advance(100_000_000)
    assert actor.runs == 2 and sup.restarts() == {"listener": 1}
    assert "SubscriptionClosed" in sup.records["listener"].failures[0]
    sup.request_stop("test over")
    assert await asyncio.wait_for(task, 1) == "test over"
