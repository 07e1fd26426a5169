"""Which points move rigidly with a stage's first-pass active points across the demos (an
extension of the paper's selection: `select_active_points(rigid_bank_px=...)`).

Motion clustering cannot tell a target that never moves from the table it stands on: within
every demo both are still, so they share one motion, and a point seen in one demo only fits
any static cluster. The demos do tell them apart: each puts the target somewhere else on the
table. The first-pass points end at the same image place in every demo; mapping each demo's
view onto that end view by the similarity that carries the first-pass points there, a point
on their object lands at the same place from every demo, and a table point lands as far from
its other landings as the target moved between the demos.
"""

from __future__ import annotations

import numpy as np

from robotap.algorithms.point_selection import similarity_inliers
from robotap.algorithms.targets import apply_similarity, fit_similarity

# Anchors needed to map a view (a similarity has 4 degrees of freedom; one more to vote an
# outlier down).
MIN_ANCHORS = 4
# A view is mapped only when its inlier anchors fit the end view this well (median, px):
# a looser fit means the anchors there are mistracked, not that the view differs.
FIT_PX = 8.0


def end_pattern(tracks: np.ndarray, visible: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """[A, 2] each anchor's mean final position over the demos that see it at the end (px).

    tracks: [D, N, L, 2] px (x, y); visible: [D, N, L] bool; anchors: [A] int point indices,
    each visible at the last sample in at least one demo."""
    final = np.asarray(tracks, np.float64)[:, anchors, -1]
    seen = np.asarray(visible, bool)[:, anchors, -1]
    if not seen.any(axis=0).all():
        raise ValueError("every anchor must be visible at the segment's end in some demo")
    return (final * seen[..., None]).sum(0) / seen.sum(0)[:, None]


def end_view_positions(tracks: np.ndarray, visible: np.ndarray, anchors: np.ndarray,
                       pattern: np.ndarray) -> np.ndarray:
    """[D, N, L, 2] every visible point carried into the end view, NaN where it is not
    visible or the view could not be mapped.

    tracks: [D, N, L, 2] px; visible: [D, N, L] bool; anchors: [A] int; pattern: [A, 2] the
    anchors' end-view positions (`end_pattern`). Per (demo, sample), a robust similarity from
    the visible anchors to their pattern positions (at least MIN_ANCHORS inliers fitting
    within FIT_PX) maps the whole view."""
    tracks = np.asarray(tracks, np.float64)
    visible = np.asarray(visible, bool)
    d_count, n, length, _ = tracks.shape
    out = np.full((d_count, n, length, 2), np.nan)
    for d in range(d_count):
        for s in range(length):
            on = visible[d, anchors, s]
            if on.sum() < MIN_ANCHORS:
                continue
            src, dst = tracks[d, anchors[on], s], pattern[on]
            inl = similarity_inliers(src, dst, FIT_PX, 3.0, 3)
            if inl.sum() < MIN_ANCHORS:
                continue
            k, ca, cb = fit_similarity(src[inl], dst[inl])
            mapped = apply_similarity(k, ca, cb, src[inl])
            if np.median(np.linalg.norm(mapped - dst[inl], axis=1)) > FIT_PX:
                continue
            seen = visible[d, :, s]
            out[d, seen, s] = apply_similarity(k, ca, cb, tracks[d, seen, s])
    return out


def cross_demo_spread(positions: np.ndarray, min_demos: int = 2) -> np.ndarray:
    """[N] spread of the points' end-view places across demos (px; inf when fewer than
    `min_demos` demos place them): per demo the median over its samples, then the root of
    the summed x and y variances over demos. positions: [D, N, L, 2], NaN where unknown."""
    known = np.isfinite(positions[..., 0])  # [D, N, L]
    per_demo = np.full(positions.shape[:2] + (2,), np.nan)
    has = known.any(axis=2)
    for d in range(positions.shape[0]):
        rows = np.flatnonzero(has[d])
        per_demo[d, rows] = np.nanmedian(positions[d, rows], axis=1)
    count = has.sum(axis=0)
    spread = np.full(positions.shape[1], np.inf)
    ok = count >= min_demos
    spread[ok] = np.sqrt(np.nanvar(per_demo[:, ok], axis=0).sum(axis=1))
    return spread


def rigid_with_anchors(tracks: np.ndarray, visible: np.ndarray, anchors: np.ndarray,
                       tolerance_px: float) -> np.ndarray | None:
    """[N] bool: the points whose end-view places agree across demos within `tolerance_px`
    (`cross_demo_spread`), or None when the anchors are too few to map any view.

    tracks: [D, N, L, 2] px (x, y), each demo's segment at L aligned samples; visible:
    [D, N, L] bool; anchors: [A] int, points that end at one image place in every demo (the
    first pass's candidates)."""
    anchors = np.asarray(anchors, np.int64)
    anchors = anchors[np.asarray(visible, bool)[:, anchors, -1].any(axis=0)]
    if anchors.size < MIN_ANCHORS:
        return None
    positions = end_view_positions(tracks, visible, anchors, end_pattern(tracks, visible, anchors))
    return cross_demo_spread(positions) < tolerance_px

