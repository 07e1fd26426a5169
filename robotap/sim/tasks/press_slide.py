"""Press a held tool onto a board with about 1.5 N while following a straight path drawn on
the board (the paper's gluing analogue); score = path error (mm) and force error (N).

The force is the true contact force between tool and board (privileged), sampled at each
control step while in contact. Where the tool sits in the gripper while it presses (also
privileged) is reported beside the score: the servo moves the camera, to which the tool is
fixed, so a tool gripped off where the demos gripped it is carried off the path by as much.
The scripted demonstrator grips it centred between the jaws, its centre 17 mm below the TCP."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from robotap.sim import textures
from robotap.sim.physics import Physics, add_textured_material
from robotap.sim.robot import TCP_IN_EE
from robotap.sim.tasks.base import Task, add_box, add_distractors, sample_layout

TOOL_HALF = (0.014, 0.014, 0.03)
BOARD_HALF = (0.11, 0.06, 0.005)
PATH_HALF_LENGTH = 0.07  # along the board's x axis, through its centre
PRESS_FORCE = 1.5
CONTACT_MIN = 0.3  # N: below this the tool is not pressing
SUCCESS_COVERAGE = 0.9
SUCCESS_PATH_MM = 5.0
SUCCESS_FORCE_N = 0.5


class PressSlide(Task):
    name = "press_slide"
    tracked_bodies = ("tool", "board", "distractor_0")

    def __init__(self) -> None:
        self._samples: list[tuple[float, float, float]] = []  # (path s, lateral err, force)
        self._grip: list[np.ndarray] = []  # the tool centre in the TCP frame (EE axes), m

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        add_box(spec, "tool", TOOL_HALF, 0.05, texture_seed=41, color_index=5, friction=0.8)
        add_textured_material(spec, "board", textures.path_board_texture(42))
        body = spec.worldbody.add_body(name="board", pos=[0, 0, BOARD_HALF[2]])
        body.add_freejoint(name="board")
        geom = body.add_geom(name="board", type=mujoco.mjtGeom.mjGEOM_BOX,
                             size=list(BOARD_HALF), mass=1.5, material="board",
                             friction=[0.3, 0.005, 0.0001])
        # MuJoCo takes the larger friction of two geoms unless one has priority: without it
        # the tool's 0.8 (kept for the grasp) applied on the board, and on the Panda its
        # friction moment rocked the sliding tool between edge contacts (the contact force
        # jumping 1.2 <-> 2.1 N each control period).
        geom.priority = 1
        add_distractors(spec, 1, seed=140)

    def place_objects(self, physics: Physics, rng: np.random.Generator) -> None:
        sep = np.array([[0, 0.16, 0.09],
                        [0.16, 0, 0.15],
                        [0.09, 0.15, 0]])
        p = sample_layout(rng, sep)
        yaw = rng.uniform(-math.pi / 4, math.pi / 4, size=3)
        physics.set_free_body_pose("tool", np.array([*p[0], TOOL_HALF[2]]), yaw[0])
        physics.set_free_body_pose("board", np.array([*p[1], BOARD_HALF[2]]), yaw[1])
        physics.set_free_body_pose("distractor_0", np.array([*p[2], 0.02]), yaw[2])

    def after_reset(self, physics: Physics) -> None:
        self._samples = []
        self._grip = []

    def path_world(self, physics: Physics, points: int = 8) -> np.ndarray:
        """The path on the board's top face, [points, 3] world coordinates."""
        c = physics.body_position("board")
        r = physics.body_rotation("board")
        s = np.linspace(-PATH_HALF_LENGTH, PATH_HALF_LENGTH, points)
        local = np.stack([s, np.zeros_like(s), np.full_like(s, BOARD_HALF[2])], axis=1)
        return c + local @ r.T

    def observe(self, physics: Physics) -> None:
        force = float(physics.body_contact_force("board", "tool")[2]) * -1.0
        # force on the board from the tool points down; its magnitude is the press force.
        if force < CONTACT_MIN:
            return
        c = physics.body_position("board")
        r = physics.body_rotation("board")
        tool = physics.body_position("tool")
        tool_local = r.T @ (tool - c)
        self._samples.append((float(tool_local[0]), float(tool_local[1]), force))
        ee_pos, ee_rot = physics.ee_pose()
        self._grip.append(ee_rot.T @ (tool - ee_pos) - TCP_IN_EE)

    def grip(self) -> tuple[float, float]:
        """Where the tool sat in the gripper while pressing, medians over the contact samples
        (mm; NaN without contact): along the jaws (the EE y axis; 0 = centred, + towards the
        image bottom) and the tool centre's depth below the TCP (along the optical axis)."""
        if not self._grip:
            return math.nan, math.nan
        offset, depth = np.median(np.asarray(self._grip)[:, 1:], axis=0) * 1000.0
        return float(offset), float(depth)

    def figures(self) -> tuple[float, float, float]:
        """(coverage of the path in [0, 1], mean lateral error m, mean |force - 1.5| N)."""
        if not self._samples:
            return 0.0, math.inf, math.inf
        a = np.asarray(self._samples)
        s = np.clip(a[:, 0], -PATH_HALF_LENGTH, PATH_HALF_LENGTH)
        coverage = (s.max() - s.min()) / (2 * PATH_HALF_LENGTH)
        # error: lateral offset, plus overshoot past the ends
        over = np.maximum(np.abs(a[:, 0]) - PATH_HALF_LENGTH, 0)
        path_err = float(np.mean(np.hypot(a[:, 1], over)))
        force_err = float(np.mean(np.abs(a[:, 2] - PRESS_FORCE)))
        return float(coverage), path_err, force_err

    def success(self, physics: Physics) -> bool:
        coverage, path_err, force_err = self.figures()
        return (coverage >= SUCCESS_COVERAGE and path_err * 1000 < SUCCESS_PATH_MM
                and force_err < SUCCESS_FORCE_N)

    def score(self, physics: Physics) -> dict[str, float]:
        coverage, path_err, force_err = self.figures()
        along_jaws, depth = self.grip()
        return {"path_error_mm": path_err * 1000, "force_error_n": force_err,
                "path_coverage": coverage, "grip_offset_mm": along_jaws,
                "grip_depth_mm": depth}
