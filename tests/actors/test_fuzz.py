"""The fuzz campaign, kept: 10,000 hostile payloads per topic (robotap.bus.payload_fuzz)
through the real decode path into the actors that consume them (tracker, servo, sequencer,
force, gripper, F/T, arm on an in-memory bus, fake clock). Nothing may raise out of the decoder,
no actor may crash, and the arm may only ever be given finite commands within its limits."""

import asyncio

import numpy as np
import pytest

from robotap import topics
from robotap.actors.arm import ArmActor
from robotap.actors.base import ActorContext
from robotap.actors.devices import (
    ForceTorqueActor,
    ForceTorqueActorConfig,
    GripperActor,
    GripperActorConfig,
)
from robotap.actors.force import ForceActor
from robotap.actors.sequencer import SequencerActor, SequencerConfig
from robotap.actors.servo import ServoActor
from robotap.actors.tracker import TrackerActor
from robotap.algorithms.arm_watchdog import WatchdogConfig
from robotap.algorithms.force_control import ForceParams
from robotap.algorithms.limits import ControlLimits
from robotap.algorithms.servo import ServoParams
from robotap.algorithms.stage_machine import StageMachineParams
from robotap.bus import FakeBus
from robotap.bus.payload_fuzz import FUZZED_TOPICS, hostile_payloads
from robotap.clock import FakeClock

from .helpers import FakeGripper, ScriptedTracker, plan

PER_TOPIC = 10_000
LIMITS = ControlLimits(max_linear_speed=0.1, max_angular_speed=0.5)


class CheckingArm:
    dof = 4

    def __init__(self):
        self.moves = 0
        self.unsafe = []

    async def command_velocity(self, twist):
        v = np.asarray(twist, np.float64)
        self.moves += 1
        if (v.shape != (4,) or not np.isfinite(v).all() or np.abs(v[:3]).max() > 0.1 + 1e-9
                or abs(v[3]) > 0.5 + 1e-9):
            self.unsafe.append(v)

    async def stop(self):
        pass


class ZeroSensor:
    async def zero(self):
        pass

    async def read(self):
        return np.zeros(6), 0


async def test_ten_thousand_hostile_payloads_per_topic_crash_nothing_and_move_nothing_unsafely():
    bus, clock = FakeBus(), FakeClock(start_ns=1_000_000_000)
    ctx = ActorContext(bus, clock)
    arm = CheckingArm()
    the_plan = plan()
    actors = [
        TrackerActor("tracker", ctx, ScriptedTracker(), the_plan, in_thread=False),
        ServoActor("servo", ctx, ServoParams(), (120, 160)),
        SequencerActor("sequencer", ctx, the_plan, StageMachineParams(), SequencerConfig()),
        ForceActor("force", ctx, ForceParams()),
        GripperActor("gripper", ctx, FakeGripper(), GripperActorConfig()),
        ForceTorqueActor("ft", ctx, ZeroSensor(), ForceTorqueActorConfig()),
        ArmActor("arm", ctx, arm, WatchdogConfig(required_actors=[]), LIMITS),
    ]
    tasks = {a.name: asyncio.create_task(a.run()) for a in actors}
    # A subscriber on every topic (as the monitor has), so every payload is decoded.
    sinks = [bus.subscribe(t) for t in FUZZED_TOPICS]
    await clock.advance(0)
    rng = np.random.default_rng(20261217)
    tried = 0
    for topic in FUZZED_TOPICS:
        for k, payload in enumerate(hostile_payloads(topic, PER_TOPIC, rng)):
            bus.inject_raw(topic, payload)  # raises if anything escapes the decoder
            tried += 1
            if k % 50 == 0:
                await clock.advance(10_000_000)
    await clock.advance(500_000_000)
    # The sequencer may end its plan (fuzzed tracks time out, stages fail): an outcome, not a
    # crash. A crash is an exception out of an actor's run().
    crashed = {n: t.exception() for n, t in tasks.items()
               if t.done() and not t.cancelled() and t.exception() is not None}
    for t in tasks.values():
        t.cancel()
    await asyncio.gather(*tasks.values(), return_exceptions=True)
    stats = bus.stats()
    rejected = sum(s.decode_errors for s in stats.values())
    assert tried == PER_TOPIC * len(FUZZED_TOPICS)
    assert crashed == {}
    assert arm.unsafe == []
    # Most hostile payloads are refused at the door, and each refusal is counted per topic
    # (the rest are valid messages: dropped fields with defaults, ignored extra fields).
    assert rejected > 0.5 * tried, {k: s.decode_errors for k, s in stats.items()}
    for topic in FUZZED_TOPICS:
        assert stats[topic.key].decode_errors > 0.4 * PER_TOPIC, topic.key
        assert stats[topic.key].received + stats[topic.key].decode_errors >= PER_TOPIC
    assert len(sinks) == len(FUZZED_TOPICS)


@pytest.mark.parametrize("depth", [1000, 100_000])
def test_deeply_nested_payloads_are_counted_not_raised(depth):
    bus = FakeBus()

    async def go():
        sub = bus.subscribe(topics.SERVO_COMMAND)
        bus.inject_raw(topics.SERVO_COMMAND, b"\x91" * depth + b"\xc0")
        return sub.poll()

    assert asyncio.run(go()) is None
    assert bus.stats()[topics.SERVO_COMMAND.key].decode_errors == 1
