"""Cleaning a plan's target tracks: a demo track that disagrees with the stage's other points is
a tracking error, not a motion to imitate.

A servo stage's active points lie on the object the stage moves relative to the camera, so in
any demo frame their positions are close to one image similarity (the camera's 4-DoF motion) of
their positions at the segment's end, on which the demos agree (the paper's `cross_demo_var`
selects points for that). A point off that similarity in a frame was mis-tracked there (a jump
to a look-alike, an occluder followed): it is marked not visible in that demo frame, so neither
the goal nor the nearest-demo choice uses it.
"""

from __future__ import annotations

import numpy as np

from robotap.algorithms.point_selection import similarity_inliers

__all__ = ["consensus_final", "clean_target_tracks"]


def consensus_final(tracks: np.ndarray, visibility: np.ndarray, threshold: float = 0.5
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Each point's median over demos of its last-frame position.

    tracks [D, T, N, 2] px, visibility [D, T, N]. Returns points [N, 2] (NaN where no demo sees
    the point at its end) and the number of demos that see it there [N].
    """
    last = np.asarray(tracks, dtype=np.float64)[:, -1]
    seen = np.asarray(visibility)[:, -1] >= threshold
    masked = np.where(seen[..., None], last, np.nan)
    count = seen.sum(axis=0)
    out = np.full(last.shape[1:], np.nan)
    has = count > 0
    out[has] = np.nanmedian(masked[:, has], axis=0)
    return out, count


def clean_target_tracks(tracks: np.ndarray, visibility: np.ndarray, min_px: float = 8.0,
                        mads: float = 3.0, min_points: int = 6, threshold: float = 0.5
                        ) -> tuple[np.ndarray, int]:
    """Visibility with the inconsistent demo-frame positions set to 0.

    tracks [D, T, N, 2] px, visibility [D, T, N] in [0, 1]. In each demo frame with at least
    `min_points` points visible there and at the consensus end, the points off the robust
    similarity to the consensus end (`point_selection.similarity_inliers`, residual above
    max(min_px, median + mads MADs)) are marked 0. Frames with fewer points are left alone.
    Returns (visibility [D, T, N] float32, how many demo-frame positions were dropped).
    """
    tracks = np.asarray(tracks, dtype=np.float64)
    vis = np.array(visibility, dtype=np.float32)
    goal, _ = consensus_final(tracks, vis, threshold)
    has_goal = np.isfinite(goal).all(axis=1)
    dropped = 0
    d_count, t_count = vis.shape[:2]
    for d in range(d_count):
        for t in range(t_count):
            idx = np.flatnonzero((vis[d, t] >= threshold) & has_goal
                                 & np.isfinite(tracks[d, t]).all(axis=1))
            if idx.size < min_points:
                continue
            inl = similarity_inliers(tracks[d, t, idx], goal[idx], min_px, mads, 3)
            if np.count_nonzero(inl) < min_points:
                continue
            vis[d, t, idx[~inl]] = 0.0
            dropped += int(np.count_nonzero(~inl))
    return vis, dropped
