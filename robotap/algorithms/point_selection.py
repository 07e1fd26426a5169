"""Which tracked points the servo uses this step (appendix "Controller Implementation Details",
"Point selection").

TAPIR gives every point a visibility in [0, 1]. The controller sums the visibility in the current
frame and in the demo frame being followed and keeps only the most confidently tracked 30 %:
outliers from the tracker would otherwise dominate the solve when the true error is small.
"""

from __future__ import annotations

import math
from typing import Annotated, NamedTuple

import msgspec
import numpy as np

__all__ = ["PointSelectionParams", "PointSelection", "select_active_points"]


class PointSelectionParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """top_fraction: share of the stage's points kept, ranked by summed visibility (paper: 0.3).
    min_points: fewer usable points than this means no command at all, never a command from
        two or three points (a 4-DoF solve needs at least 2; 8 leaves margin for outliers).
        The kept count is also at least this, when that many are usable, so a stage with few
        points (e.g. 20, whose 30 % is 6) still servos.
    visibility_threshold: a point counts as visible in a frame when its visibility is at least
        this (TAPIR's occlusion logit threshold of 0.5); a point must be visible in both the
        current frame and the target frame to be usable.
    """

    top_fraction: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.3
    min_points: Annotated[int, msgspec.Meta(ge=2)] = 8
    visibility_threshold: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.5


_DEFAULT_SELECTION = PointSelectionParams()  # frozen: safe to share as a default


class PointSelection(NamedTuple):
    """mask: [N] bool, the points used. count: mask.sum(). reason: '' when count >= min_points,
    otherwise why there is no command."""

    mask: np.ndarray
    count: int
    reason: str


def select_active_points(
    current_points: np.ndarray,
    current_visibility: np.ndarray,
    target_points: np.ndarray,
    target_visibility: np.ndarray,
    params: PointSelectionParams = _DEFAULT_SELECTION,
) -> PointSelection:
    """The points to servo on this step.

    current_points, target_points: [N, 2] pixels (x, y); a non-finite coordinate makes the point
        unusable. current_visibility, target_visibility: [N] in [0, 1] (NaN = not visible).
    Keeps the top `ceil(top_fraction * N)` (at least `min_points`) of the usable points by
    `current_visibility + target_visibility`; ties keep the lower index. Returns an empty mask
    and a reason when fewer than `min_points` are usable.
    """
    vis_c = np.asarray(current_visibility, dtype=np.float64)
    vis_t = np.asarray(target_visibility, dtype=np.float64)
    cur = np.asarray(current_points)
    tgt = np.asarray(target_points)
    n = vis_c.shape[0]
    if vis_t.shape != (n,) or cur.shape != (n, 2) or tgt.shape != (n, 2):
        raise ValueError(
            "select_active_points: shapes disagree: current_points "
            f"{cur.shape}, current_visibility {vis_c.shape}, target_points {tgt.shape}, "
            f"target_visibility {vis_t.shape} (expected [N, 2], [N], [N, 2], [N])"
        )
    thr = params.visibility_threshold
    # NaN compares False, so a NaN visibility is "not visible" without a separate check.
    usable = (vis_c >= thr) & (vis_t >= thr)
    usable &= np.isfinite(cur).all(axis=1) & np.isfinite(tgt).all(axis=1)
    n_usable = int(np.count_nonzero(usable))
    if n_usable < params.min_points:
        return PointSelection(
            np.zeros(n, dtype=bool),
            0,
            f"only {n_usable} of {n} points visible in both the current and the target frame "
            f"(need {params.min_points})",
        )
    keep = min(max(math.ceil(params.top_fraction * n), params.min_points), n_usable)
    if keep == n_usable:
        return PointSelection(usable, n_usable, "")
    score = np.where(usable, vis_c + vis_t, -np.inf)
    order = np.argsort(-score, kind="stable")
    mask = np.zeros(n, dtype=bool)
    mask[order[:keep]] = True
    return PointSelection(mask, keep, "")
