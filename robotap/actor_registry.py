"""Actor names -> how to build them from the runtime config and this process's resources.

The registry is the one place that knows which driver, plan or tracker each actor gets;
actors receive those and their own config structs, never the whole config.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from robotap.actors.arm import ArmActor
from robotap.actors.base import Actor, ActorContext
from robotap.actors.devices import CameraActor, ForceTorqueActor, GripperActor
from robotap.actors.force import ForceActor
from robotap.actors.monitor import MonitorActor
from robotap.actors.recorder import RecorderActor
from robotap.actors.sequencer import SequencerActor
from robotap.actors.servo import ServoActor
from robotap.actors.tracker import TrackerActor
from robotap.clock import Clock
from robotap.config import DevicesSection, RuntimeConfig
from robotap.motion_plan import MotionPlan, load_plan


@dataclass
class Resources:
    """What the actors of this process share: drivers (opened once), the plan, the tracker."""

    camera: Any = None
    arm: Any = None
    gripper: Any = None
    force_torque: Any = None
    world: Any = None  # the SimWorld when devices.backend == "sim" (the oracle tracker reads it)
    # The devices' own timeline when they are simulated (time is the physics time; the
    # runtime drives it with the actors); None: the wall clock.
    clock: Clock | None = None
    # Simulated seconds between a frame's capture and its tracks (`sim.perception_latency_s`);
    # 0 on hardware, where the latency is real.
    perception_latency_s: float | str = 0.0
    plan: MotionPlan | None = None
    tracker: Any = None
    # Set by the local operator (SIGUSR1 to this process) to release a protective stop.
    release_stop: asyncio.Event | None = None
    run_dir: Path = Path("runs/latest")
    # Drivers the run must open (`async with`) before its actors start and close after.
    to_open: list[Any] = field(default_factory=list)


Builder = Callable[[str, ActorContext, RuntimeConfig, Resources], Actor]


def _need(res: Resources, what: str, actor: str) -> Any:
    value = getattr(res, what)
    if value is None:
        hint = {"plan": "set plan.path", "tracker": "set [tracker]"}.get(
            what, "devices.backend provides none")
        raise ValueError(f"actor {actor} needs a {what} ({hint})")
    return value


def _image_size(plan: MotionPlan) -> tuple[int, int]:
    for stage in plan.stages:
        seg = getattr(stage, "segment", None)
        if seg is not None:
            return seg.image_size
    raise ValueError("the plan has no servo or force stage")


ACTORS: dict[str, Builder] = {
    "camera": lambda n, ctx, cfg, r: CameraActor(n, ctx, _need(r, "camera", n), cfg.camera),
    "gripper": lambda n, ctx, cfg, r: GripperActor(n, ctx, _need(r, "gripper", n), cfg.gripper),
    "ft": lambda n, ctx, cfg, r: ForceTorqueActor(n, ctx, _need(r, "force_torque", n), cfg.ft),
    "arm": lambda n, ctx, cfg, r: ArmActor(n, ctx, _need(r, "arm", n), cfg.arm.watchdog,
                                           cfg.control.limits, cfg.arm.dof,
                                           release=r.release_stop),
    "tracker": lambda n, ctx, cfg, r: TrackerActor(
        n, ctx, _need(r, "tracker", n), _need(r, "plan", n), in_thread=r.clock is None,
        latency_s=r.perception_latency_s),
    "sequencer": lambda n, ctx, cfg, r: SequencerActor(
        n, ctx, _need(r, "plan", n), cfg.control, cfg.sequencer),
    "servo": lambda n, ctx, cfg, r: ServoActor(
        n, ctx, cfg.control.servo, _image_size(_need(r, "plan", n))),
    "force": lambda n, ctx, cfg, r: ForceActor(n, ctx, cfg.control.force),
    "monitor": lambda n, ctx, cfg, r: MonitorActor(n, ctx, cfg.monitor, r.run_dir),
    "recorder": lambda n, ctx, cfg, r: RecorderActor(n, ctx, _need(r, "arm", n), cfg.recorder),
}

HARDWARE = {"camera", "arm", "gripper", "ft", "recorder"}
NEEDS_PLAN = {"tracker", "sequencer", "servo"}


def build_actor(name: str, ctx: ActorContext, cfg: RuntimeConfig, res: Resources) -> Actor:
    if name not in ACTORS:
        raise ValueError(f"unknown actor {name!r} (known: {', '.join(sorted(ACTORS))})")
    return ACTORS[name](name, ctx, cfg, res)


def open_resources(cfg: RuntimeConfig, actor_names: list[str], run_dir: Path,
                   world: Any = None, plan: MotionPlan | None = None) -> Resources:
    """Open what the chosen actors need and nothing else: a tracker-only process on a GPU
    host opens no robot hardware, an arm-only process loads no plan."""
    from robotap.tracking.factory import make_tracker

    names = set(actor_names)
    res = Resources(run_dir=run_dir)
    sim = isinstance(cfg.devices, DevicesSection)
    if not sim and cfg.tracker.backend == "oracle":
        raise ValueError("tracker.backend = 'oracle' needs devices.backend = 'sim'")
    if sim and (names & HARDWARE or (cfg.tracker.backend == "oracle" and "tracker" in names)):
        if world is None:
            from robotap.drivers.sim.devices import SimWorld

            world = SimWorld.create(cfg.sim)
            if cfg.sim.realtime:  # another process, or a person, is on the wall clock
                world.clock.pace_realtime()
        res.world, res.clock = world, world.clock
        res.perception_latency_s = cfg.sim.perception_latency_s
        res.camera, res.arm = world.camera, world.arm
        if cfg.sim.arm_driver == "franka" and "arm" in names:
            from robotap.drivers.sim.franka_backend import franka_arm_on

            res.arm = franka_arm_on(world)
            res.to_open.append(res.arm)
        res.gripper, res.force_torque = world.gripper, world.force_torque
    if names & NEEDS_PLAN:
        if plan is None:
            from robotap.config import plan_path

            path = cfg.plan.path or (str(plan_path(cfg)) if sim else "")
            if not path:
                raise ValueError(f"actors {sorted(names & NEEDS_PLAN)} need plan.path")
            plan = load_plan(path)
        res.plan = plan
    if "tracker" in names:
        res.tracker = make_tracker(cfg.tracker, res.world)
    return res
