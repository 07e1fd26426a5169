"""Pick a textured cube and place it on a textured target pad; score = placement error (mm)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from robotap.sim import textures
from robotap.sim.physics import Physics, add_textured_material
from robotap.sim.tasks.base import (
    SPAWN_HIGH,
    SPAWN_LOW,
    Task,
    add_box,
    add_distractors,
    sample_layout,
)

CUBE_HALF = 0.0225
PAD_HALF = (0.055, 0.055, 0.002)
SUCCESS_MM = 15.0


@dataclass(frozen=True)
class Placement:
    """A fixed arrangement of pad and cube (the precision protocol's configurations) instead
    of the seeded random layout. World metres and radians; the cube's start is drawn per seed
    within +-cube_jitter_m per axis (the paper's gear went back "within several centimeters")
    and a yaw within +-cube_yaw_rad. place_tcp_yaw: the scripted demonstrator's gripper yaw
    relative to the pad when it sets the cube down (None: whatever yaw the grasp left, which
    differs per demo by up to 90 degrees, so the demos' last frames see the pad turned by
    different angles and their average is no view the arm can reach)."""

    pad_xy: tuple[float, float]
    pad_yaw: float
    cube_xy: tuple[float, float]
    cube_jitter_m: float = 0.02
    cube_yaw_rad: float = math.pi / 4
    place_tcp_yaw: float | None = None


def offset_in_pad_frame_mm(cube_xy: np.ndarray, pad_xy: np.ndarray, pad_yaw: float
                           ) -> tuple[float, float]:
    """(cube - pad) in world metres, rotated into the pad's frame (by -pad_yaw), in mm."""
    d = np.asarray(cube_xy, float)[:2] - np.asarray(pad_xy, float)[:2]
    c, s = math.cos(pad_yaw), math.sin(pad_yaw)
    return float((c * d[0] + s * d[1]) * 1000), float((-s * d[0] + c * d[1]) * 1000)


class PickPlace(Task):
    name = "pick_place"
    tracked_bodies = ("cube", "pad", "distractor_0", "distractor_1")
    object_body = "cube"
    target_body = "pad"
    # None: every reset draws a random layout from its seed. Set to fix pad and cube.
    placement: Placement | None = None
    release_target = "pad"  # the random layouts release square to the pad (Task)

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        add_box(spec, "cube", (CUBE_HALF,) * 3, 0.08, texture_seed=11, color_index=0)
        add_textured_material(spec, "pad", textures.target_texture(12))
        pad = spec.worldbody.add_body(name="pad", pos=[0, 0, PAD_HALF[2]])
        pad.add_freejoint(name="pad")
        pad.add_geom(name="pad", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(PAD_HALF), mass=0.5,
                     material="pad", friction=[1.0, 0.005, 0.0001])
        add_distractors(spec, 2)

    def place_objects(self, physics: Physics, rng: np.random.Generator) -> None:
        # cube, pad, two distractors; separations keep the open fingers clear of the others.
        sep = np.array([[0, 0.14, 0.10, 0.10],
                        [0.14, 0, 0.12, 0.12],
                        [0.10, 0.12, 0, 0.05],
                        [0.10, 0.12, 0.05, 0]])
        if self.placement is not None:
            self._place_fixed(physics, rng, sep)
            return
        p = sample_layout(rng, sep)
        yaw = rng.uniform(-math.pi / 4, math.pi / 4, size=4)
        physics.set_free_body_pose("cube", np.array([*p[0], CUBE_HALF]), yaw[0])
        physics.set_free_body_pose("pad", np.array([*p[1], PAD_HALF[2]]), yaw[1])
        physics.set_free_body_pose("distractor_0", np.array([*p[2], 0.02]), yaw[2])
        physics.set_free_body_pose("distractor_1", np.array([*p[3], 0.016]), yaw[3])

    def _place_fixed(self, physics: Physics, rng: np.random.Generator, sep: np.ndarray) -> None:
        pl = self.placement
        cube = np.asarray(pl.cube_xy) + rng.uniform(-pl.cube_jitter_m, pl.cube_jitter_m, 2)
        # The distractors go anywhere in the spawn area clear of the cube and the pad.
        fixed = np.array([cube, pl.pad_xy])
        for _ in range(2000):
            d = rng.uniform(SPAWN_LOW, SPAWN_HIGH, size=(2, 2))
            p = np.concatenate([fixed, d])
            dist = np.linalg.norm(p[:, None] - p[None], axis=-1)
            if np.all(dist[2:, :] + np.eye(4)[2:, :] >= sep[2:, :]):
                break
        else:
            raise RuntimeError(f"no room for the distractors around {pl}")
        yaw = rng.uniform(-math.pi / 4, math.pi / 4, size=2)
        physics.set_free_body_pose("cube", np.array([*cube, CUBE_HALF]),
                                   float(rng.uniform(-pl.cube_yaw_rad, pl.cube_yaw_rad)))
        physics.set_free_body_pose("pad", np.array([*pl.pad_xy, PAD_HALF[2]]), pl.pad_yaw)
        physics.set_free_body_pose("distractor_0", np.array([*p[2], 0.02]), yaw[0])
        physics.set_free_body_pose("distractor_1", np.array([*p[3], 0.016]), yaw[1])

    def release_tcp_yaw(self, physics: Physics) -> float | None:
        """As `Task.release_tcp_yaw`; a fixed placement says its own (`place_tcp_yaw`)."""
        if self.placement is None:
            return super().release_tcp_yaw(physics)
        relative = self.placement.place_tcp_yaw
        return None if relative is None else physics.body_yaw("pad") + relative

    def placement_offset_mm(self, physics: Physics) -> tuple[float, float]:
        """Cube centre minus pad centre in the pad's own frame (x, y along its edges), mm:
        what the paper's graph paper measures."""
        return offset_in_pad_frame_mm(physics.body_position("cube")[:2],
                                      physics.body_position("pad")[:2], physics.body_yaw("pad"))

    def placement_error_mm(self, physics: Physics) -> float:
        d = physics.body_position("cube")[:2] - physics.body_position("pad")[:2]
        return float(np.linalg.norm(d) * 1000)

    def on_target(self, physics: Physics) -> bool:
        cube_z = physics.body_position("cube")[2]
        pad_top = physics.body_position("pad")[2] + PAD_HALF[2]
        return abs(cube_z - (pad_top + CUBE_HALF)) < 0.004

    def success(self, physics: Physics) -> bool:
        return (self.placement_error_mm(physics) < SUCCESS_MM and self.on_target(physics)
                and self.released(physics, "cube"))

    def score(self, physics: Physics) -> dict[str, float]:
        return {"placement_error_mm": self.placement_error_mm(physics)}
