"""What every task shares: the `Task` interface (dm_control style: the task adds objects to the
world, resets them by seed, scores; `Physics` steps) and helpers to add textured objects."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import mujoco
import numpy as np

from robotap.sim import textures
from robotap.sim.physics import Physics, add_textured_material

# Home pose of the camera (EE frame origin): above the table centre, looking down. From here
# a 58 deg camera sees about 0.58 x 0.44 m of table, which contains every object's spawn area.
HOME_EE = np.array([0.0, 0.0, 0.40])
# Spawn area (world x, y) for object centres, inside the home view with margin.
SPAWN_LOW = np.array([-0.15, -0.10])
SPAWN_HIGH = np.array([0.15, 0.10])

_PALETTE = [(0.9, 0.2, 0.1), (0.15, 0.35, 0.9), (0.2, 0.75, 0.25), (0.65, 0.2, 0.75),
            (0.95, 0.6, 0.1), (0.1, 0.7, 0.75)]


def add_box(spec: mujoco.MjSpec, name: str, half: tuple[float, float, float], mass: float,
            texture_seed: int, color_index: int, friction: float = 1.0) -> None:
    """A free-floating textured box called `name` (body and geom share the name)."""
    mat = add_textured_material(
        spec, name, textures.object_texture(texture_seed, _PALETTE[color_index % len(_PALETTE)]),
        cube=True)
    body = spec.worldbody.add_body(name=name, pos=[0, 0, half[2]])
    body.add_freejoint(name=name)
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), mass=mass,
                  material=mat, friction=[friction, 0.005, 0.0001])


def add_cylinder(spec: mujoco.MjSpec, name: str, radius: float, half_height: float, mass: float,
                 texture_seed: int, color_index: int,
                 texrepeat: tuple[float, float] = (2.0, 1.0)) -> None:
    """A free-floating textured upright cylinder (its 2D texture `texrepeat` times over)."""
    img = textures.object_texture(texture_seed, _PALETTE[color_index % len(_PALETTE)])
    mat = add_textured_material(spec, name, img, texrepeat=texrepeat)
    body = spec.worldbody.add_body(name=name, pos=[0, 0, half_height])
    body.add_freejoint(name=name)
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[radius, half_height, 0],
                  mass=mass, material=mat, friction=[1.0, 0.005, 0.0001])


def add_distractors(spec: mujoco.MjSpec, count: int, seed: int = 100) -> list[str]:
    """Small objects that are not part of the task (they move between episodes)."""
    names = []
    for i in range(count):
        name = f"distractor_{i}"
        if i % 2 == 0:
            add_cylinder(spec, name, 0.018, 0.02, 0.05, seed + i, 2 + i)
        else:
            add_box(spec, name, (0.016, 0.016, 0.016), 0.04, seed + i, 3 + i)
        names.append(name)
    return names


def sample_layout(rng: np.random.Generator, min_dist: np.ndarray, tries: int = 2000
                  ) -> np.ndarray:
    """Positions [K, 2] in the spawn area with |p_i - p_j| >= min_dist[i, j] (rejection sampling).

    Deterministic for a given generator state."""
    k = min_dist.shape[0]
    for _ in range(tries):
        p = rng.uniform(SPAWN_LOW, SPAWN_HIGH, size=(k, 2))
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        if np.all(d[np.triu_indices(k, 1)] >= min_dist[np.triu_indices(k, 1)]):
            return p
    raise RuntimeError(f"could not place {k} objects with separations {min_dist.tolist()}")


def wrap_angle(a: float, period: float = 2 * math.pi) -> float:
    """`a` wrapped into [-period/2, period/2)."""
    return (a + period / 2) % period - period / 2


class Task(ABC):
    """A task: objects in the world, a seeded reset, a success test and a score.

    `tracked_bodies`: bodies whose surface points are worth tracking (the oracle and the
    TAP-Vid generator sample points on these)."""

    name: str = ""
    tracked_bodies: tuple[str, ...] = ()
    max_seconds: float = 40.0
    # The scripted demonstrator sets the held object down with the gripper at `release_yaw`
    # (rad) relative to the body `release_target` (None: at whatever yaw the grasp left). A
    # person lines a part up with what it goes on; the paper's point selection relies on it
    # (the target's points "end up at the same place across all demos"). Measured on
    # pick_place: with the grasp's yaw the demos' final views of the pad disagreed by up to
    # 73 deg and two thirds of its points failed `cross_demo_var`.
    release_target: str | None = None
    release_yaw: float | None = 0.0

    @abstractmethod
    def add_objects(self, spec: mujoco.MjSpec) -> None:
        """Add this task's bodies to the world spec (called once, before compiling)."""

    @abstractmethod
    def place_objects(self, physics: Physics, rng: np.random.Generator) -> None:
        """Set object poses for a new episode."""

    def release_tcp_yaw(self, physics: Physics) -> float | None:
        """The world yaw the scripted demonstrator releases at (None: the grasp's)."""
        if self.release_target is None or self.release_yaw is None:
            return None
        return physics.body_yaw(self.release_target) + self.release_yaw

    def reset(self, physics: Physics, seed: int) -> None:
        """Same seed -> same initial state, bit for bit."""
        mujoco.mj_resetData(physics.model, physics.data)
        rng = np.random.default_rng(seed)
        physics.noise_rng = np.random.default_rng([seed, 4242])
        physics.reset_robot(HOME_EE, yaw=0.0)
        self.place_objects(physics, rng)
        mujoco.mj_forward(physics.model, physics.data)
        physics.settle_and_tare()
        self.after_reset(physics)

    def after_reset(self, physics: Physics) -> None:
        """Hook for tasks that keep per-episode state."""
        return None

    def observe(self, physics: Physics) -> None:
        """Called after every control step (tasks whose score depends on the path use it)."""
        return None

    @abstractmethod
    def success(self, physics: Physics) -> bool:
        """Whether the task is done as asked."""

    @abstractmethod
    def score(self, physics: Physics) -> dict[str, float]:
        """Named task figures (errors in mm or N)."""

    def released(self, physics: Physics, body: str) -> bool:
        """`body` does not touch the fingers and the gripper is open."""
        m, d = physics.model, physics.data
        b = m.body(body).id
        fingers = {m.body("finger_left").id, m.body("finger_right").id}
        for i in range(d.ncon):
            b1, b2 = m.geom_bodyid[d.contact.geom1[i]], m.geom_bodyid[d.contact.geom2[i]]
            if {b1, b2} & fingers and b in (b1, b2):
                return False
        return True
