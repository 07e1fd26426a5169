"""Which tracked points ride with the camera: left out of a stage once the camera has moved
sideways under them and they stayed put, far from their goals.

Why: a point tracker can put a stage's points on something the wrist camera carries (the held
object, the fingers): a false acquisition on the grasped peg's texture, say. Such points keep
their image places whatever the arm does, so the servo law's error through them never shrinks
and the arm is driven at its speed limit for as long as the stage lasts (insert, classical
tracker, held-out 2005, 2009, 2017: the place stage at 160 px of error, the camera moving at
0.1 m/s for 60 s and the peg carried 0.6 m away). Points the demos also saw riding (the
held object where the demos held it) sit at their goals and are left alone: only a point
that rides *and* is far from its goal says the camera cannot bring it there.

The judgement is over a window, as the rotation watch's: from a snapshot of the visible
points until the lateral camera translation sent to the arm since then nets `after_m`. A
scene point at depth Z then moves about f * after_m / Z pixels (3 cm at 1 m with the sim's
433 px focal length: 13 px); a point that moved less than `still_px` rides with the camera.
Lateral translation only: the zoom (vz) leaves the image centre in place and the rotation
(wz) its axis, so neither tells riders apart everywhere in the image.
"""

from __future__ import annotations

from typing import Annotated, NamedTuple

import msgspec
import numpy as np

__all__ = ["RideWatchParams", "RideTrack", "watch_riders", "without_riders"]


class RideWatchParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """after_m: the net lateral camera translation (m, the arm's commanded camera-frame vx,
    vy integrated over the frames) at which a window is judged; 0 turns the watch off (the
    paper). still_px: a point whose image displacement over the window is below this rides
    with the camera. min_error_px: only riders at least this far from their goal are left out."""

    after_m: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.0
    still_px: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 4.0
    min_error_px: Annotated[float, msgspec.Meta(ge=0.0)] = 20.0


class RideTrack(NamedTuple):
    """The watch's memory within one query set of one stage.

    key: what the memory is for (the caller's: stage and query set); None before any frame.
    snapshot: [N, 2] float64 the points at the window's start (NaN where not visible then).
    net_m: [2] the lateral camera translation sent since the snapshot (m).
    riders: [N] bool, the points left out for the rest of this key.
    windows: how many windows were judged.
    """

    key: object = None
    snapshot: np.ndarray | None = None
    net_m: np.ndarray | None = None
    riders: np.ndarray | None = None
    windows: int = 0


def watch_riders(track: RideTrack, key: object, points: np.ndarray, visible: np.ndarray,
                 goals: np.ndarray | None, moved_m: np.ndarray,
                 params: RideWatchParams) -> tuple[RideTrack, np.ndarray]:
    """One frame: `points` [N, 2] px and `visible` [N] bool of the stage's points, `goals`
    [N, 2] px the servo's current goal for each (NaN or None: none), `moved_m` [2] the lateral
    camera translation (x, y, m) sent to the arm since the previous frame. A new `key` starts
    afresh (a new stage, or the tracker's points found again from another query set).
    Returns the new track and [N] bool, the points newly found riding on this frame."""
    points = np.asarray(points, np.float64)
    n = points.shape[0]
    none = np.zeros(n, bool)
    if params.after_m <= 0.0:
        return track, none
    visible = np.asarray(visible, bool)
    now = np.where(visible[:, None], points, np.nan)
    if track.key != key or track.riders is None or track.riders.shape != (n,):
        return RideTrack(key, now, np.zeros(2), none.copy(), 0), none
    net = track.net_m + np.asarray(moved_m, np.float64)[:2]
    if float(np.hypot(*net)) < params.after_m:
        return track._replace(net_m=net), none
    # Visible at both ends of the window; a point occluded in between may have jumped.
    both = np.isfinite(track.snapshot).all(axis=1) & visible
    still = both & (np.linalg.norm(now - track.snapshot, axis=1) < params.still_px)
    if goals is not None:
        goals = np.asarray(goals, np.float64)
        error = np.linalg.norm(points - goals, axis=1)
        far = np.isfinite(error) & (error >= params.min_error_px)
    else:
        far = np.ones(n, bool)
    new = still & far & ~track.riders
    return RideTrack(key, now, np.zeros(2), track.riders | new, track.windows + 1), new


def without_riders(visibility: np.ndarray, track: RideTrack, key: object) -> np.ndarray:
    """`visibility` [N] with the riders of `key` set to 0 (unchanged for another key)."""
    visibility = np.asarray(visibility)
    if track.key != key or track.riders is None or track.riders.shape != visibility.shape:
        return visibility
    return np.where(track.riders, 0.0, visibility).astype(visibility.dtype)
