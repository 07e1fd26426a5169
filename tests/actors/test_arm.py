import asyncio

import numpy as np
import pytest

from robotap import messages as m
from robotap import topics
from robotap.actors.arm import ArmActor
from robotap.actors.base import ActorContext
from robotap.algorithms.arm_watchdog import WatchdogConfig
from robotap.algorithms.limits import ControlLimits
from robotap.bus import FakeBus
from robotap.clock import FakeClock

MS = 1_000_000


class RecordingArm:
    def __init__(self):
        self.log = []  # (kind, twist)

    dof = 4

    async def command_velocity(self, twist):
        self.log.append(("move", np.array(twist)))

    async def stop(self):
        self.log.append(("stop", None))

    def last(self):
        return self.log[-1]


@pytest.fixture
async def rig():
    bus, clock = FakeBus(), FakeClock(start_ns=10_000 * MS)
    arm = RecordingArm()
    limits = ControlLimits(max_linear_speed=0.1, max_angular_speed=0.5,
                           max_linear_accel=None, max_angular_accel=None)
    actor = ArmActor("arm", ActorContext(bus, clock), arm,
                     WatchdogConfig(period_s=0.1, command_timeout_s=0.15, max_track_age_s=0.3,
                                    required_actors=[]),
                     limits)
    task = asyncio.create_task(actor.run())
    await clock.advance(0)
    yield bus, clock, arm, actor
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
    await actor.on_stop()


def servo(bus, clock, twist, capture_age_ms=20):
    now = clock.now_ns()
    bus.publish(topics.SERVO_COMMAND, m.VelocityCommand(
        stamp_ns=now, twist=list(twist), capture_ns=now - capture_age_ms * MS))


async def test_fresh_command_is_forwarded_at_once_and_clamped(rig):
    bus, clock, arm, actor = rig
    servo(bus, clock, [0.05, -0.3, 0.0, 0.1])
    await clock.advance(1 * MS)
    kind, v = arm.last()
    assert kind == "move"
    np.testing.assert_allclose(v, [0.05, -0.1, 0.0, 0.1])  # vy clamped to 0.1 m/s
    sent = bus.sent(topics.ARM_COMMAND)[-1]
    assert sent.reason == "speed-limited" and sent.capture_ns == sent.stamp_ns - 20 * MS  # sent before time moved


async def test_missing_commands_mean_zero_within_one_period_of_going_stale(rig):
    bus, clock, arm, actor = rig
    servo(bus, clock, [0.05, 0, 0, 0])
    await clock.advance(1 * MS)
    assert arm.last()[0] == "move"
    # Command stamped at t0 goes stale at t0 + 150 ms; the watchdog ticks every 100 ms
    # after the last send, so the arm is stopped by t0 + 250 ms at the latest.
    await clock.advance(250 * MS)
    assert arm.last()[0] == "stop"
    assert "stale" in bus.sent(topics.ARM_COMMAND)[-1].reason
    # ...and stays stopped until a fresh command comes.
    await clock.advance(500 * MS)
    assert all(k == "stop" for k, _ in arm.log[-4:])
    servo(bus, clock, [0.02, 0, 0, 0])
    await clock.advance(1 * MS)
    assert arm.last()[0] == "move"


async def test_stale_tracks_stop_the_arm(rig):
    bus, clock, arm, actor = rig
    servo(bus, clock, [0.05, 0, 0, 0], capture_age_ms=400)
    await clock.advance(1 * MS)
    assert arm.last()[0] == "stop"
    assert "tracks stale" in bus.sent(topics.ARM_COMMAND)[-1].reason


async def test_protective_stop_is_immediate_and_latched_until_released(rig):
    bus, clock, arm, actor = rig
    servo(bus, clock, [0.05, 0, 0, 0])
    await clock.advance(1 * MS)
    bus.publish(topics.PROTECTIVE_STOP, m.ProtectiveStop(stamp_ns=clock.now_ns(), source="op",
                                                         reason="operator"))
    await clock.advance(0)
    assert arm.last()[0] == "stop"
    for _ in range(3):
        servo(bus, clock, [0.05, 0, 0, 0])
        await clock.advance(30 * MS)
        assert arm.last()[0] == "stop"
    assert "protective stop: operator" in bus.sent(topics.ARM_COMMAND)[-1].reason
    # A release over the bus does nothing: anyone on the bus could send it.
    bus.publish(topics.PROTECTIVE_STOP, m.ProtectiveStop(stamp_ns=clock.now_ns(), source="op",
                                                         engaged=False, reason="cleared"))
    servo(bus, clock, [0.05, 0, 0, 0])
    await clock.advance(1 * MS)
    assert arm.last()[0] == "stop" and actor.remote_releases_ignored == 1


async def test_only_the_local_operator_releases_a_protective_stop():
    bus, clock = FakeBus(), FakeClock(start_ns=10_000 * MS)
    arm, release = RecordingArm(), asyncio.Event()
    actor = ArmActor("arm", ActorContext(bus, clock), arm, WatchdogConfig(required_actors=[]),
                     ControlLimits(max_linear_accel=None, max_angular_accel=None),
                     release=release)
    task = asyncio.create_task(actor.run())
    await clock.advance(0)
    bus.publish(topics.PROTECTIVE_STOP, m.ProtectiveStop(stamp_ns=clock.now_ns(), reason="x"))
    await clock.advance(1 * MS)
    release.set()                        # the operator, on the robot's host
    await clock.advance(100 * MS)        # taken at the next period at the latest
    servo(bus, clock, [0.05, 0, 0, 0])
    await clock.advance(1 * MS)
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
    assert arm.last()[0] == "move" and not release.is_set()
    assert bus.sent(topics.PROTECTIVE_STOP)[-1].engaged is False


async def test_force_phase_replaces_the_vertical_component(rig):
    bus, clock, arm, actor = rig
    bus.publish(topics.FORCE_COMMAND, m.ForceCommand(stamp_ns=clock.now_ns(), active=True,
                                                     vz=-0.004, target_n=1.5))
    servo(bus, clock, [0.01, 0.02, 0.08, 0.0])
    await clock.advance(1 * MS)
    np.testing.assert_allclose(arm.last()[1], [0.01, 0.02, -0.004, 0.0])


async def test_silent_required_actor_stops_the_arm():
    bus, clock = FakeBus(), FakeClock(start_ns=10_000 * MS)
    arm = RecordingArm()
    actor = ArmActor("arm", ActorContext(bus, clock), arm,
                     WatchdogConfig(required_actors=["tracker"], heartbeat_timeout_s=1.0),
                     ControlLimits(max_linear_accel=None, max_angular_accel=None))
    task = asyncio.create_task(actor.run())
    await clock.advance(0)  # let the actor subscribe
    try:
        bus.publish(topics.HEARTBEAT, m.Heartbeat(stamp_ns=clock.now_ns(), actor="tracker", seq=0))
        servo(bus, clock, [0.01, 0, 0, 0])
        await clock.advance(1 * MS)
        assert arm.last()[0] == "move"
        for _ in range(12):  # commands keep coming, heartbeats do not
            servo(bus, clock, [0.01, 0, 0, 0])
            await clock.advance(100 * MS)
        assert arm.last()[0] == "stop"
        assert "tracker silent" in bus.sent(topics.ARM_COMMAND)[-1].reason
        [stop] = bus.sent(topics.PROTECTIVE_STOP)  # latched for everyone, once
        assert stop.engaged and "tracker silent" in stop.reason
        bus.publish(topics.HEARTBEAT, m.Heartbeat(stamp_ns=clock.now_ns(), actor="tracker", seq=9))
        servo(bus, clock, [0.01, 0, 0, 0])
        await clock.advance(1 * MS)
        assert arm.last()[0] == "stop"  # back, but the stop stays until released
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


async def test_cancel_leaves_the_arm_stopped(rig):
    bus, clock, arm, actor = rig
    servo(bus, clock, [0.05, 0, 0, 0])
    await clock.advance(1 * MS)
    await actor.on_stop()
    assert arm.last()[0] == "stop"


async def test_an_arm_fault_becomes_a_latched_protective_stop_with_the_reason(rig):
    from robotap.drivers.errors import ArmFault

    bus, clock, arm, actor = rig

    async def reflex(twist):
        raise ArmFault("franka", "cartesian_reflex: collision detected", "reflex", True)

    arm.command_velocity = reflex
    servo(bus, clock, [0.05, 0, 0, 0])
    await clock.advance(1 * MS)
    assert arm.last()[0] == "stop"
    [stop] = bus.sent(topics.PROTECTIVE_STOP)
    assert stop.engaged and "collision detected" in stop.reason and stop.source == "arm"
    servo(bus, clock, [0.05, 0, 0, 0])
    await clock.advance(1 * MS)
    assert arm.last()[0] == "stop"
    assert "protective stop" in bus.sent(topics.ARM_COMMAND)[-1].reason


async def test_a_command_is_sent_once_and_never_repeated_by_the_watchdog(rig):
    bus, clock, arm, actor = rig
    servo(bus, clock, [0.05, 0, 0, 0])
    await clock.advance(140 * MS)     # a tick at +100 ms: the command is still fresh
    assert [k for k, _ in arm.log] == ["move"]  # ...and is not sent again (driver holds it)
    await clock.advance(110 * MS)
    assert arm.last()[0] == "stop"


async def test_a_future_stamp_cannot_keep_a_command_alive(rig):
    bus, clock, arm, actor = rig
    now = clock.now_ns()
    bus.publish(topics.SERVO_COMMAND, m.VelocityCommand(
        stamp_ns=now + 3600 * 10**9, source="intruder", twist=[0.1, 0, 0, 0],
        capture_ns=now + 3600 * 10**9))
    await clock.advance(1 * MS)
    assert all(k == "stop" for k, _ in arm.log)
    assert actor.refused == {"intruder: stamped": 1}
    # A command whose stamp is already past the timeout when it arrives is refused too.
    bus.publish(topics.SERVO_COMMAND, m.VelocityCommand(
        stamp_ns=clock.now_ns() - 200 * MS, source="slow", twist=[0.1, 0, 0, 0]))
    await clock.advance(1 * MS)
    assert all(k == "stop" for k, _ in arm.log) and actor.refused["slow: already"] == 1
    # A good command judged by its arrival: one stamped 50 ms ago (clock offset within the
    # skew bound) still goes stale 150 ms after it arrived, not after its stamp.
    t0 = clock.now_ns()
    bus.publish(topics.SERVO_COMMAND, m.VelocityCommand(
        stamp_ns=t0 + 40 * MS, twist=[0.05, 0, 0, 0]))
    await clock.advance(1 * MS)
    assert arm.last()[0] == "move"
    await clock.advance(250 * MS)
    assert arm.last()[0] == "stop"


async def test_heartbeats_count_from_arrival_not_from_their_stamps():
    bus, clock = FakeBus(), FakeClock(start_ns=10_000 * MS)
    arm = RecordingArm()
    actor = ArmActor("arm", ActorContext(bus, clock), arm,
                     WatchdogConfig(heartbeat_timeout_s=0.5, required_actors=["servo"]),
                     ControlLimits())
    task = asyncio.create_task(actor.run())
    await clock.advance(0)
    # One heartbeat stamped an hour ahead, then silence: the actor is silent after 0.5 s.
    bus.publish(topics.HEARTBEAT, m.Heartbeat(stamp_ns=clock.now_ns() + 3600 * 10**9,
                                              actor="servo", seq=0))
    for _ in range(8):
        await clock.advance(100 * MS)
        servo(bus, clock, [0.01, 0, 0, 0])
    await clock.advance(1 * MS)
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
    assert actor.stop_reason.startswith("actor servo silent")
    assert bus.sent(topics.PROTECTIVE_STOP)[-1].engaged
