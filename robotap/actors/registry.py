"""Actor names -> how to build them from the runtime config and the devices.

The registry is the one place that knows which driver each actor owns; actors themselves
receive drivers and config structs, never the whole config.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from robotap.actors.arm import ArmActor
from robotap.actors.base import Actor, ActorContext
from robotap.actors.devices import CameraActor, ForceTorqueActor, GripperActor
from robotap.config import RuntimeConfig


@dataclass
class Devices:
    """Drivers of this process, opened once and shared by the actors that own them."""

    camera: Any = None
    arm: Any = None
    gripper: Any = None
    force_torque: Any = None
    world: Any = None  # the SimWorld when devices.backend == "sim"
    extra: dict[str, Any] = field(default_factory=dict)


Builder = Callable[[str, ActorContext, RuntimeConfig, Devices], Actor]


def _require(devices: Devices, what: str, actor: str) -> Any:
    driver = getattr(devices, what)
    if driver is None:
        raise ValueError(f"actor {actor} needs a {what} driver, and devices.backend provides none")
    return driver


ACTORS: dict[str, Builder] = {
    "camera": lambda n, ctx, cfg, dev: CameraActor(n, ctx, _require(dev, "camera", n), cfg.camera),
    "gripper": lambda n, ctx, cfg, dev: GripperActor(n, ctx, _require(dev, "gripper", n), cfg.gripper),
    "ft": lambda n, ctx, cfg, dev: ForceTorqueActor(n, ctx, _require(dev, "force_torque", n), cfg.ft),
    "arm": lambda n, ctx, cfg, dev: ArmActor(n, ctx, _require(dev, "arm", n), cfg.arm.watchdog,
                                             cfg.arm.limits, cfg.arm.dof),
}


def build_actor(name: str, ctx: ActorContext, cfg: RuntimeConfig, devices: Devices) -> Actor:
    if name not in ACTORS:
        raise ValueError(f"unknown actor {name!r} (known: {', '.join(sorted(ACTORS))})")
    return ACTORS[name](name, ctx, cfg, devices)


def open_devices(cfg: RuntimeConfig, actor_names: list[str]) -> Devices:
    """Open the drivers the chosen actors need (nothing else: a tracker-only process on a GPU
    host opens no robot hardware)."""
    needs_hardware = {"camera", "arm", "gripper", "ft"} & set(actor_names)
    if not needs_hardware:
        return Devices()
    if cfg.devices.backend == "sim":
        from robotap.drivers.sim.devices import SimWorld

        world = SimWorld.create(cfg.sim)
        return Devices(camera=world.camera, arm=world.arm, gripper=world.gripper,
                       force_torque=world.force_torque, world=world)
    raise ValueError(f"devices.backend {cfg.devices.backend!r} is not available")
