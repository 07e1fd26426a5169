"""Stack a small block on a larger one; score = xy offset of the top block (mm)."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from robotap.sim.physics import Physics
from robotap.sim.tasks.base import Task, add_box, add_distractors, sample_layout

TOP_HALF = 0.02
BASE_HALF = 0.028
SUCCESS_MM = 12.0


class Stack(Task):
    name = "stack"
    tracked_bodies = ("block_top", "block_base", "distractor_0", "distractor_1")
    release_target = "block_base"

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        add_box(spec, "block_top", (TOP_HALF,) * 3, 0.06, texture_seed=21, color_index=4)
        add_box(spec, "block_base", (BASE_HALF,) * 3, 0.3, texture_seed=22, color_index=1)
        add_distractors(spec, 2, seed=120)

    def place_objects(self, physics: Physics, rng: np.random.Generator) -> None:
        sep = np.array([[0, 0.13, 0.10, 0.10],
                        [0.13, 0, 0.10, 0.10],
                        [0.10, 0.10, 0, 0.05],
                        [0.10, 0.10, 0.05, 0]])
        p = sample_layout(rng, sep)
        yaw = rng.uniform(-math.pi / 4, math.pi / 4, size=4)
        physics.set_free_body_pose("block_top", np.array([*p[0], TOP_HALF]), yaw[0])
        physics.set_free_body_pose("block_base", np.array([*p[1], BASE_HALF]), yaw[1])
        physics.set_free_body_pose("distractor_0", np.array([*p[2], 0.02]), yaw[2])
        physics.set_free_body_pose("distractor_1", np.array([*p[3], 0.016]), yaw[3])

    def offset_mm(self, physics: Physics) -> float:
        d = physics.body_position("block_top")[:2] - physics.body_position("block_base")[:2]
        return float(np.linalg.norm(d) * 1000)

    def success(self, physics: Physics) -> bool:
        top_z = physics.body_position("block_top")[2]
        base_top = physics.body_position("block_base")[2] + BASE_HALF
        return (self.offset_mm(physics) < SUCCESS_MM and abs(top_z - base_top - TOP_HALF) < 0.004
                and self.released(physics, "block_top"))

    def score(self, physics: Physics) -> dict[str, float]:
        return {"stack_offset_mm": self.offset_mm(physics)}
