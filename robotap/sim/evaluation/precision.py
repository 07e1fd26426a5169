"""The paper's precision protocol ("Real world precision" and its appendix) on the simulated
`pick_place` task: where the pad and cube go, and how placements are summarised.

6 demos from 3 demo configurations (2 each), then runs at three new pad placements:
- Near: the pad at the centroid of the demos' pads (between them, closer to each other
  demo than any two demos are to each other), the same yaw, the cube where the demos had it;
- Far: the pad on the opposite side of the workspace (mirrored in x), the cube on the other
  side of the pad (the paper's "the gear was on the other side of the target");
- Rotated: the pad yawed 90 degrees from every demo, at a location no demo used.

World metres, radians. The demos' pads lie in the -x half of the table with the cubes in the
+x half, so after the grasp the pad is beside the gripper in the wrist view, not behind it
(the gripper hides the image's +y side, world -y of the camera at yaw 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robotap.sim.tasks.pick_place import Placement

# The demonstrator sets the cube down with the gripper square to the pad in every demo, as a
# person aligning a part with a target would: the final phase servoes to the average of the
# demos' last frames, which is only a reachable view if they agree (the paper's "funnel").
DEMO_PLACEMENTS: tuple[Placement, ...] = (
    Placement(pad_xy=(-0.12, 0.07), pad_yaw=0.0, cube_xy=(0.08, 0.06), place_tcp_yaw=0.0),
    Placement(pad_xy=(-0.12, -0.07), pad_yaw=0.0, cube_xy=(0.08, -0.04), place_tcp_yaw=0.0),
    Placement(pad_xy=(-0.03, 0.0), pad_yaw=0.0, cube_xy=(0.12, 0.02), place_tcp_yaw=0.0),
)
DEMOS_PER_PLACEMENT = 2


def _centroid(placements: tuple[Placement, ...]) -> tuple[float, float]:
    c = np.mean([p.pad_xy for p in placements], axis=0)
    return float(c[0]), float(c[1])


CONDITIONS: dict[str, Placement] = {
    "near": Placement(pad_xy=_centroid(DEMO_PLACEMENTS), pad_yaw=0.0, cube_xy=(0.10, 0.0)),
    "far": Placement(pad_xy=(0.12, 0.0), pad_yaw=0.0, cube_xy=(-0.08, 0.0)),
    "rotated": Placement(pad_xy=(0.0, 0.08), pad_yaw=math.pi / 2, cube_xy=(0.10, -0.06)),
}
CONDITION_LABELS = {"demos": "Demos", "near": "Near", "far": "Far", "rotated": "Rotated"}

# Table precision_table of the paper (mm): mean x, sqrt(var x), mean y, sqrt(var y).
PAPER_TABLE: dict[str, tuple[float, float, float, float]] = {
    "demos": (0.96, 0.63, -2.29, 1.42),
    "near": (-4.66, 0.63, -3.82, 2.00),
    "far": (-5.57, 1.03, -4.14, 1.64),
    "rotated": (-1.48, 1.27, -2.85, 1.15),
}


def demo_placement(k: int) -> Placement:
    """The configuration of demo k (0-based): demos 2i and 2i+1 share configuration i."""
    if not 0 <= k < len(DEMO_PLACEMENTS) * DEMOS_PER_PLACEMENT:
        raise ValueError(f"demo index {k} outside 0..{len(DEMO_PLACEMENTS) * DEMOS_PER_PLACEMENT - 1}")
    return DEMO_PLACEMENTS[k // DEMOS_PER_PLACEMENT]


@dataclass(frozen=True)
class PlacementStats:
    """Placement error statistics of one condition, mm, in the pad's frame.

    bias: the norm of the mean (x, y) error (a systematic offset); spread: the RMS of the two
    per-axis standard deviations, sqrt((std_x^2 + std_y^2) / 2) (the repeatability)."""

    n: int
    mean_x: float
    std_x: float
    mean_y: float
    std_y: float

    @property
    def bias(self) -> float:
        return math.hypot(self.mean_x, self.mean_y)

    @property
    def spread(self) -> float:
        return math.sqrt((self.std_x ** 2 + self.std_y ** 2) / 2)


def placement_stats(offsets_mm: np.ndarray) -> PlacementStats:
    """offsets_mm: [N, 2] (x, y) placement errors in mm. Sample standard deviation (ddof 1;
    0 for a single placement); NaN everywhere for none."""
    a = np.asarray(offsets_mm, float).reshape(-1, 2)
    n = a.shape[0]
    if n == 0:
        return PlacementStats(0, math.nan, math.nan, math.nan, math.nan)
    std = a.std(axis=0, ddof=1) if n > 1 else np.zeros(2)
    mean = a.mean(axis=0)
    return PlacementStats(n, float(mean[0]), float(std[0]), float(mean[1]), float(std[1]))


def paper_stats(condition: str) -> PlacementStats:
    mx, sx, my, sy = PAPER_TABLE[condition]
    return PlacementStats(30 if condition != "demos" else 6, mx, sx, my, sy)


def min_distance_to_demos(xy: tuple[float, float]) -> float:
    """Distance (m) from a pad position to the nearest demo pad."""
    return float(min(math.dist(xy, p.pad_xy) for p in DEMO_PLACEMENTS))
