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

__all__ = ["PointSelectionParams", "PointSelection", "select_servo_points", "similarity_inliers"]


class PointSelectionParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """top_fraction: share of the stage's points kept, ranked by summed visibility (paper: 0.3).
    min_points: fewer usable points than this means no command at all, never a command from
        two or three points (a 4-DoF solve needs at least 2; 8 leaves margin for outliers).
        The kept count is also at least this, when that many are usable, so a stage with few
        points (e.g. 20, whose 30 % is 6) still servos.
    visibility_threshold: a point counts as visible in a frame when its visibility is at least
        this (TAPIR's occlusion logit threshold of 0.5); a point must be visible in both the
        current frame and the target frame to be usable.
    reject_outliers: an extension (off in the paper's controller): drop points whose motion
        to the target disagrees with the others'. The points of a stage lie on one object, so
        current -> target is close to one image similarity (the 4-DoF camera motion); a
        robust fit of it (median-based, `outlier_iterations` reweighting passes) marks as
        outliers the points off it by more than max(`outlier_min_px`, `outlier_mads` robust
        standard deviations). A tracker that jumps to a look-alike or follows an occluder
        gives such points; the paper's top-30 % by visibility cannot see them.
    """

    top_fraction: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.3
    min_points: Annotated[int, msgspec.Meta(ge=2)] = 8
    visibility_threshold: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.5
    reject_outliers: bool = False
    outlier_min_px: Annotated[float, msgspec.Meta(gt=0.0)] = 8.0
    outlier_mads: Annotated[float, msgspec.Meta(gt=0.0)] = 3.0
    outlier_iterations: Annotated[int, msgspec.Meta(ge=1, le=10)] = 3


_DEFAULT_SELECTION = PointSelectionParams()  # frozen: safe to share as a default


class PointSelection(NamedTuple):
    """mask: [N] bool, the points used. count: mask.sum(). reason: '' when count >= min_points,
    otherwise why there is no command."""

    mask: np.ndarray
    count: int
    reason: str


def select_servo_points(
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
            "select_servo_points: shapes disagree: current_points "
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
    if params.reject_outliers:
        idx = np.flatnonzero(usable)
        inl = similarity_inliers(cur[idx], tgt[idx], params.outlier_min_px, params.outlier_mads,
                                 params.outlier_iterations)
        if np.count_nonzero(inl) >= params.min_points:
            usable[idx[~inl]] = False
            n_usable = int(np.count_nonzero(usable))
    keep = min(max(math.ceil(params.top_fraction * n), params.min_points), n_usable)
    if keep == n_usable:
        return PointSelection(usable, n_usable, "")
    score = np.where(usable, vis_c + vis_t, -np.inf)
    order = np.argsort(-score, kind="stable")
    mask = np.zeros(n, dtype=bool)
    mask[order[:keep]] = True
    return PointSelection(mask, keep, "")


def similarity_inliers(src: np.ndarray, dst: np.ndarray, min_px: float, mads: float,
                       iterations: int) -> np.ndarray:
    """[M] bool: the points whose src -> dst motion fits one robust 2D similarity.

    src, dst: [M, 2] pixels (x, y), M >= 2. The fit starts from the median translation (robust
    to any minority of outliers), then alternates a weighted least-squares similarity (scale,
    rotation, translation) over the current inliers with re-thresholding the residuals at
    max(min_px, mads * 1.4826 * MAD). Costs a few 2x2 solves: cheap enough for every step.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    m = src.shape[0]
    if m < 3:
        return np.ones(m, dtype=bool)
    d = dst - src
    residual = np.hypot(d[:, 0] - _median(d[:, 0]), d[:, 1] - _median(d[:, 1]))
    inliers = residual <= _threshold(residual, min_px, mads)
    for _ in range(iterations):
        if np.count_nonzero(inliers) < 3:
            break
        a, b = src[inliers], dst[inliers]
        ca, cb = a.mean(axis=0), b.mean(axis=0)
        ax, ay = (a - ca).T
        bx, by = (b - cb).T
        denom = float(ax @ ax + ay @ ay)
        if denom <= 1e-12:
            break
        # dst - cb ~ [[p, -q], [q, p]] (src - ca): scale * rotation, least squares.
        p = float(ax @ bx + ay @ by) / denom
        q = float(ax @ by - ay @ bx) / denom
        sx, sy = (src - ca).T
        residual = np.hypot(dst[:, 0] - cb[0] - (p * sx - q * sy),
                            dst[:, 1] - cb[1] - (q * sx + p * sy))
        inliers = residual <= _threshold(residual[inliers], min_px, mads)
    return inliers


def _threshold(residual: np.ndarray, min_px: float, mads: float) -> float:
    med = _median(residual)
    mad = _median(np.abs(residual - med))
    return max(min_px, med + mads * 1.4826 * mad)


def _median(x: np.ndarray) -> float:
    """np.median of a 1-D array without its overhead (it runs several times a control step)."""
    n = x.shape[0]
    k = n // 2
    part = np.partition(x, k - 1 if n % 2 == 0 else k)
    if n % 2:
        return float(part[k])
    return 0.5 * float(part[k - 1] + np.min(part[k:]))
