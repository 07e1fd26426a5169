"""Insert a round peg into a square-walled hole with a few mm of clearance; score = depth (mm)
and xy offset (mm)."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from robotap.sim import textures
from robotap.sim.physics import Physics, add_textured_material
from robotap.sim.tasks.base import Task, add_cylinder, add_distractors, sample_layout

PEG_RADIUS = 0.011
PEG_HALF_HEIGHT = 0.035
HOLE_HALF = 0.0135  # 2.5 mm radial clearance
WALL_T = 0.015  # wall thickness
WALL_HALF_H = 0.015  # walls are 30 mm tall
INSERT_BOTTOM = 0.004  # the demonstrator aims the peg bottom this high above the table
SUCCESS_DEPTH = 0.015


class Insert(Task):
    name = "insert"
    tracked_bodies = ("peg", "fixture", "distractor_0", "distractor_1")
    release_target = "fixture"

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        # The peg's texture once over, and each of the fixture's walls and faces its own: with
        # one image repeated (the peg's twice across its top, every wall's faces the same) the
        # parts had exact copies of themselves 10-40 mm apart, and the classical tracker's
        # live matches jumped between them (insert, classical: 0/20 held out at 045b358).
        add_cylinder(spec, "peg", PEG_RADIUS, PEG_HALF_HEIGHT, 0.03, texture_seed=31,
                     color_index=0, texrepeat=(1.0, 1.0))
        for i in range(4):
            add_textured_material(spec, f"fixture_wall{i}",
                                  textures.cube_faces(32 + i, (0.2, 0.5, 0.9), size=64),
                                  cube=True)
        body = spec.worldbody.add_body(name="fixture", pos=[0, 0, 0])
        body.add_freejoint(name="fixture")
        off = HOLE_HALF + WALL_T / 2
        long_half = HOLE_HALF + WALL_T
        for i, (x, y, hx, hy) in enumerate([(off, 0, WALL_T / 2, long_half),
                                            (-off, 0, WALL_T / 2, long_half),
                                            (0, off, HOLE_HALF, WALL_T / 2),
                                            (0, -off, HOLE_HALF, WALL_T / 2)]):
            body.add_geom(name=f"fixture_wall{i}", type=mujoco.mjtGeom.mjGEOM_BOX,
                          size=[hx, hy, WALL_HALF_H], pos=[x, y, WALL_HALF_H], mass=0.5,
                          material=f"fixture_wall{i}", friction=[0.6, 0.005, 0.0001])
        add_distractors(spec, 2, seed=130)

    def place_objects(self, physics: Physics, rng: np.random.Generator) -> None:
        sep = np.array([[0, 0.14, 0.10, 0.10],
                        [0.14, 0, 0.11, 0.11],
                        [0.10, 0.11, 0, 0.05],
                        [0.10, 0.11, 0.05, 0]])
        p = sample_layout(rng, sep)
        yaw = rng.uniform(-math.pi / 4, math.pi / 4, size=4)
        physics.set_free_body_pose("peg", np.array([*p[0], PEG_HALF_HEIGHT]), yaw[0])
        physics.set_free_body_pose("fixture", np.array([*p[1], 0.0]), yaw[1])
        physics.set_free_body_pose("distractor_0", np.array([*p[2], 0.02]), yaw[2])
        physics.set_free_body_pose("distractor_1", np.array([*p[3], 0.016]), yaw[3])

    def depth_mm(self, physics: Physics) -> float:
        """How far the peg's bottom is below the hole's rim."""
        bottom = physics.body_position("peg")[2] - PEG_HALF_HEIGHT
        rim = physics.body_position("fixture")[2] + 2 * WALL_HALF_H
        return float((rim - bottom) * 1000)

    def offset_mm(self, physics: Physics) -> float:
        d = physics.body_position("peg")[:2] - physics.body_position("fixture")[:2]
        return float(np.linalg.norm(d) * 1000)

    def success(self, physics: Physics) -> bool:
        upright = physics.body_rotation("peg")[2, 2] > math.cos(math.radians(15))
        return (self.depth_mm(physics) > SUCCESS_DEPTH * 1000 and
                self.offset_mm(physics) < HOLE_HALF * 1000 and upright)

    def score(self, physics: Physics) -> dict[str, float]:
        return {"insertion_depth_mm": self.depth_mm(physics),
                "peg_offset_mm": self.offset_mm(physics)}
