"""Sim drivers: `SimCamera`, `SimArm`, `SimGripper`, `SimForceTorque` on one `SimWorld`
(physics + task + `SimClock`). Control code sees only the protocols in
robotap/drivers/protocols.py; time moves when the clock's `run()` steps the physics.

    world = SimWorld.create(SimConfig(task="pick_place", seed=3))
    camera, arm, gripper, ft = world.camera, world.arm, world.gripper, world.force_torque
    async with anyio/asyncio task group: start world.clock.run(), then the actors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robotap.drivers.errors import ArmFault
from robotap.drivers.protocols import ArmState, Frame
from robotap.sim import robot
from robotap.sim.clock import SimClock
from robotap.sim.config import SimConfig
from robotap.sim.demonstrator import rotation_to_quat
from robotap.sim.physics import Physics, build_world
from robotap.sim.tasks import Task, make_task

# Where every episode's clock starts (1 s: stamps stay positive and clear of the -1 "none").
EPISODE_START_NS = 1_000_000_000


@dataclass
class SimWorld:
    physics: Physics
    task: Task
    clock: SimClock

    @classmethod
    def create(cls, config: SimConfig) -> SimWorld:
        """Build the task's world and reset it with `config.seed`."""
        task = make_task(config.task)
        physics = build_world(config, task.add_objects)
        task.reset(physics, config.seed)
        return cls(physics, task, SimClock(physics))

    def reset(self, seed: int) -> None:
        """A new episode: the task's initial state for `seed`, and the clock at
        `EPISODE_START_NS`, the same for every episode. An episode must not depend on the
        ones before it in the process: with a clock that kept counting, every stamp (and
        every float of seconds made from one) differed with the episode's place in the
        batch, and seed 1002 of pick_place ended 17.9 mm off alone but ran out of time as the
        third of five. Actors, bus and drivers are made anew per episode, so no stamp of the
        last episode is compared with one of this."""
        self.task.reset(self.physics, seed)
        self.clock.offset_ns = EPISODE_START_NS - self.physics.time_ns

    @property
    def camera(self) -> SimCamera:
        return SimCamera(self)

    @property
    def arm(self) -> SimArm:
        return SimArm(self)

    @property
    def gripper(self) -> SimGripper:
        return SimGripper(self)

    @property
    def force_torque(self) -> SimForceTorque:
        return SimForceTorque(self)


class SimCamera:
    """Renders the wrist camera at the current physics time (one render per physics instant)."""

    def __init__(self, world: SimWorld, width: int | None = None, height: int | None = None
                 ) -> None:
        self.world = world
        self.width = width or world.physics.config.camera_width
        self.height = height or world.physics.config.camera_height
        self._cached: Frame | None = None

    async def read(self) -> Frame:
        t = self.world.clock.now_ns()
        if self._cached is None or self._cached.t_ns != t:
            image = self.world.physics.render(self.width, self.height)
            self._cached = Frame(image, t)
        return self._cached


class SimArm:
    """The 4-DoF (x, y, z, rz) wrist. A 6-vector command is accepted if wx = wy = 0.

    Teaching mode (`set_teaching`) refuses velocity commands, as the real arms do; the
    simulated person's hand then moves the wrist (`hand_velocity`)."""

    dof = 4

    def __init__(self, world: SimWorld) -> None:
        self.world = world
        self.teaching = False

    async def set_teaching(self, enabled: bool) -> None:
        if enabled:
            await self.stop()
        self.teaching = enabled
        # The Panda goes into guiding mode (its motors idle, the hand pushes the cuff).
        self.world.physics.set_teaching(enabled)

    def hand_velocity(self, velocity: np.ndarray) -> None:
        """The person's hand moving the wrist in teaching mode: [4] m/s, rad/s."""
        if not self.teaching:
            raise ArmFault("sim arm", "moved by hand outside teaching mode", "robot_mode", True)
        self.world.physics.set_ee_velocity(np.asarray(velocity, dtype=float))

    async def command_velocity(self, velocity: np.ndarray) -> None:
        if self.teaching:
            raise ArmFault("sim arm", "velocity command while in teaching mode", "robot_mode",
                           True)
        v = np.asarray(velocity, dtype=float)
        if v.shape == (6,):
            if abs(v[3]) > 1e-12 or abs(v[4]) > 1e-12:
                raise ValueError(f"sim arm is 4-DoF (x, y, z, rz): wx, wy must be 0, got {v[3:5]}")
            v = v[[0, 1, 2, 5]]
        if v.shape != (4,):
            raise ValueError(f"velocity command must have 4 or 6 entries, got shape {v.shape}")
        self.world.physics.watch_collisions()
        reflex = self.world.physics.reflex()
        if reflex is not None:
            # As the real Panda's reflexes: it stops, and the runtime latches a protective stop
            # naming why (a pose out of reach from the base otherwise stalls silently against
            # the limit until the stage's timeout; a blocked approach presses on).
            self.world.physics.set_ee_velocity(np.zeros(4))
            name, why = reflex
            if name == "cartesian_reflex":
                raise ArmFault("sim arm", f"cartesian_reflex: {why}", "reflex", True)
            raise ArmFault("sim arm", f"{why}: the commanded pose is out of the arm's reach",
                           "limit", True)
        self.world.physics.set_ee_velocity(v)

    async def read(self) -> ArmState:
        ph = self.world.physics
        pos, rot = ph.ee_pose()
        return ArmState(pos, rotation_to_quat(rot), ph.ee_velocity(), self.world.clock.now_ns())

    async def stop(self) -> None:
        self.world.physics.set_ee_velocity(np.zeros(4))


class SimGripper:
    max_width = robot.MAX_WIDTH

    def __init__(self, world: SimWorld) -> None:
        self.world = world

    async def set_width(self, width: float) -> None:
        self.world.physics.set_gripper_width(float(width))

    async def open(self) -> None:
        await self.set_width(self.max_width)

    async def close(self) -> None:
        await self.set_width(0.0)

    async def width(self) -> float:
        return self.world.physics.gripper_width()

    async def opening(self) -> float:
        return float(np.clip(self.world.physics.gripper_width() / self.max_width, 0.0, 1.0))

    async def is_holding(self) -> bool:
        return self.world.physics.gripper_holding()


class SimForceTorque:
    def __init__(self, world: SimWorld) -> None:
        self.world = world
        self._zero = np.zeros(6)

    async def read(self) -> tuple[np.ndarray, int]:
        return self.world.physics.wrench() - self._zero, self.world.clock.now_ns()

    async def zero(self) -> None:
        self._zero = self.world.physics.wrench()
