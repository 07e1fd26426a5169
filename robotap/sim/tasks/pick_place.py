"""Pick a textured cube and place it on a textured target pad; score = placement error (mm)."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from robotap.sim import textures
from robotap.sim.physics import Physics, add_textured_material
from robotap.sim.tasks.base import Task, add_box, add_distractors, sample_layout

CUBE_HALF = 0.0225
PAD_HALF = (0.055, 0.055, 0.002)
SUCCESS_MM = 15.0


class PickPlace(Task):
    name = "pick_place"
    tracked_bodies = ("cube", "pad", "distractor_0", "distractor_1")
    object_body = "cube"
    target_body = "pad"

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
        p = sample_layout(rng, sep)
        yaw = rng.uniform(-math.pi / 4, math.pi / 4, size=4)
        physics.set_free_body_pose("cube", np.array([*p[0], CUBE_HALF]), yaw[0])
        physics.set_free_body_pose("pad", np.array([*p[1], PAD_HALF[2]]), yaw[1])
        physics.set_free_body_pose("distractor_0", np.array([*p[2], 0.02]), yaw[2])
        physics.set_free_body_pose("distractor_1", np.array([*p[3], 0.016]), yaw[3])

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
