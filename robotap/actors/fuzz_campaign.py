"""The bus fuzz campaign: hostile payloads (`robotap.bus.payload_fuzz`) for every topic through
the real decode path into the actors that consume them, on an in-memory bus with a fake clock.

`run_campaign(per_topic, seed)` builds the control path around a 16-point, two-stage plan
(tracker with a perfect scripted tracker, servo, sequencer, force, gripper, F/T, arm with a
recording arm that checks every command), injects `per_topic` payloads per topic, and reports
per topic what was tried, refused at decode (counted by the bus), accepted, and whether any
actor crashed or the arm was ever given a non-finite or over-limit command. Used by
tests/actors/test_fuzz.py (10,000 per topic) and `robotap-bench fuzz`.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field

import numpy as np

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
from robotap.arrays import pack
from robotap.bus import FakeBus
from robotap.bus.payload_fuzz import FUZZED_TOPICS, hostile_payloads
from robotap.clock import FakeClock
from robotap.motion_plan import GripperStage, MotionPlan, ServoStage, make_servo_segment
from robotap.tracking.protocol import QueryFeatures

LIMITS = ControlLimits(max_linear_speed=0.1, max_angular_speed=0.5)
_H, _W, _N = 120, 160, 16


@dataclass
class TopicResult:
    tried: int = 0
    refused: int = 0  # decode errors counted by the bus
    accepted: int = 0  # valid messages of the topic, handed to its subscribers


@dataclass
class CampaignResult:
    topics: dict[str, TopicResult] = field(default_factory=dict)
    crashed: dict[str, str] = field(default_factory=dict)  # actor -> exception
    unsafe_commands: list[list[float]] = field(default_factory=list)
    arm_commands: int = 0

    @property
    def payloads(self) -> int:
        return sum(t.tried for t in self.topics.values())


class _CheckingArm:
    dof = 4

    def __init__(self, result: CampaignResult) -> None:
        self.result = result

    async def command_velocity(self, twist) -> None:
        v = np.asarray(twist, np.float64)
        self.result.arm_commands += 1
        if (v.shape != (4,) or not np.isfinite(v).all()
                or np.abs(v[:3]).max() > LIMITS.max_linear_speed + 1e-9
                or abs(v[3]) > LIMITS.max_angular_speed + 1e-9):
            self.result.unsafe_commands.append([float(x) for x in np.ravel(v)])

    async def stop(self) -> None:
        pass


class _Tracker:
    """A perfect tracker: the query grid where it is."""

    name = "campaign"

    def __init__(self) -> None:
        self.n = 0

    def fingerprint(self) -> str:
        return "campaign-1"

    def set_queries(self, features: QueryFeatures) -> None:
        self.n = features.count

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return _grid()[: self.n], np.ones(self.n, np.float32)


class _Gripper:
    max_width = 0.085

    async def set_width(self, width: float) -> None:
        pass

    async def open(self) -> None:
        pass

    async def close(self) -> None:
        pass

    async def width(self) -> float:
        return 0.05

    async def opening(self) -> float:
        return 0.6

    async def is_holding(self) -> bool:
        return False


class _Sensor:
    async def zero(self) -> None:
        pass

    async def read(self) -> tuple[np.ndarray, int]:
        return np.zeros(6), 0


def _grid() -> np.ndarray:
    xs, ys = np.meshgrid(np.linspace(50, 110, 4), np.linspace(30, 90, 4))
    return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float32)


def campaign_plan() -> MotionPlan:
    goal = _grid()
    features = QueryFeatures("campaign", "campaign-1", _N, {"xy": pack(goal)})
    seg = make_servo_segment(features, np.stack([goal, goal])[None],
                             np.ones((1, 2, _N), np.float32), (_H, _W),
                             point_ids=np.arange(100, 100 + _N))
    return MotionPlan(task_name="fuzz", tracker_backend="campaign",
                      tracker_fingerprint="campaign-1",
                      stages=[ServoStage(name="reach", segment=seg),
                              GripperStage(name="grasp", action="close", target_width_m=0.02)])


async def run_campaign(per_topic: int, seed: int = 0) -> CampaignResult:
    result = CampaignResult()
    bus, clock = FakeBus(), FakeClock(start_ns=1_000_000_000)
    ctx = ActorContext(bus, clock)
    plan = campaign_plan()
    actors = [
        TrackerActor("tracker", ctx, _Tracker(), plan, in_thread=False),
        ServoActor("servo", ctx, ServoParams(), (_H, _W)),
        SequencerActor("sequencer", ctx, plan, StageMachineParams(), SequencerConfig()),
        ForceActor("force", ctx, ForceParams()),
        GripperActor("gripper", ctx, _Gripper(), GripperActorConfig()),
        ForceTorqueActor("ft", ctx, _Sensor(), ForceTorqueActorConfig()),
        ArmActor("arm", ctx, _CheckingArm(result), WatchdogConfig(required_actors=[]), LIMITS),
    ]
    tasks = {a.name: asyncio.create_task(a.run()) for a in actors}
    # A subscriber on every topic (as the monitor has), so every payload is decoded.
    sinks = [bus.subscribe(t) for t in FUZZED_TOPICS]
    await clock.advance(0)
    rng = np.random.default_rng(seed)
    try:
        for topic in FUZZED_TOPICS:
            res = result.topics[topic.key] = TopicResult()
            for k, payload in enumerate(hostile_payloads(topic, per_topic, rng)):
                bus.inject_raw(topic, payload)  # anything escaping the decoder raises here
                res.tried += 1
                if k % 50 == 0:
                    await clock.advance(10_000_000)
            res.refused = bus.stats()[topic.key].decode_errors
            res.accepted = res.tried - res.refused
        await clock.advance(500_000_000)
        assert len(sinks) == len(FUZZED_TOPICS)
    finally:
        for name, task in tasks.items():
            # The sequencer may end its plan (an outcome); a crash is an exception.
            if task.done() and not task.cancelled() and task.exception() is not None:
                result.crashed[name] = repr(task.exception())
            task.cancel()
        await asyncio.gather(*tasks.values(), return_exceptions=True)
    return result
