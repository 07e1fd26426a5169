"""Whether the tracked points turn when the camera does: the servo's rotation held back when
they do not.

Why: the law's rz comes from the rotation between the live points and their goals. On an
object that looks the same turned (a round peg's rim) a point tracker cannot see the object
turn: its points slide along the outline and keep their places in the image while the camera
turns under them. The fitted rotation error then never shrinks, and the servo turns the camera
at its gain for as long as the stage lasts (insert, classical tracker: 4-5 rad over a 30 s
follow phase with the lateral error held at 15-25 px). Commanding a rotation the points cannot
confirm is commanding blind. So the servo compares what it commanded with what the points did,
over a window: from a snapshot of the live points until the rotation sent to the arm since
then nets `after_rad`, the image rotation of the pattern from the snapshot to now against
that net rotation (by the Jacobian's rz column, +rz turns points from +u towards +v, so one
radian commanded is one radian of pattern rotation). A window rather than frame by frame:
a frame's rotation of a small pattern is mostly tracker noise (an oracle with 1 px noise on
a 10 px peg: +-0.1-0.4 rad a frame against 0.005 commanded), while the window's stays one
measurement's noise against a signal of `after_rad`; and a robust angle (the median turn of
the segments between pairs of points) rather than a least-squares one, which one outlier
swings. Points that followed less than `min_ratio` of the window's rotation: the
rotation is not observable through them and the servo stops commanding it for the rest of
the stage; otherwise the next window starts. Translation and zoom are unaffected (J-perp
decouples them from rz).

Points that ride with the camera (a grasped object, the fingers) keep their image places
whatever the arm does, so they say nothing about whether the scene turns: after a grasp they
can be most of a stage's points (the held object is near and large), and counted in they put
the pattern's response near the fraction of points on the scene (0.1-0.3 in insert's and
pick_place's place stages, whose fixtures turn as commanded). They are told apart by how far
they have moved in the stage (`moving_with_the_scene`) and left out of the fit.
"""

from __future__ import annotations

from typing import Annotated, NamedTuple

import msgspec
import numpy as np

__all__ = ["RotationWatchParams", "RotationWatch", "pattern_rotation", "watch_rotation",
           "moving_with_the_scene", "WatchTrack", "follow_frame", "servoed"]


class RotationWatchParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """after_rad: the net rotation sent to the arm over a window (from a snapshot of the live
    points) at which the points' response is judged; 0 turns the watch off (the paper's
    controller). min_ratio: the points' rotation along the commanded one, as a fraction of
    it, below which rotation is held.
    still_fraction, still_after_px: once the stage's points have moved `still_after_px` (the
    90th percentile of their path lengths in the image), a point whose path is shorter than
    `still_fraction` of that rides with the camera and is left out (`moving_with_the_scene`)."""

    after_rad: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 0.0
    min_ratio: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.3
    still_fraction: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.2
    still_after_px: Annotated[float, msgspec.Meta(gt=0.0)] = 10.0


class RotationWatch(NamedTuple):
    """Per-stage state: the last judged window's net commanded rotation (rad, >= 0) and the
    pattern's rotation along it (rad); held: rotation no longer commanded; windows: how many
    were judged."""

    commanded_rad: float = 0.0
    followed_rad: float = 0.0
    held: bool = False
    windows: int = 0

    def ratio(self) -> float:
        """The points' rotation along the commanded one, per radian commanded (nan before any
        window was judged)."""
        if self.commanded_rad <= 0.0:
            return float("nan")
        return self.followed_rad / self.commanded_rad


def pattern_rotation(before: np.ndarray, after: np.ndarray) -> float:
    """The rotation (rad) of the point pattern `before` [N, 2] onto `after` [N, 2], positive
    from +x towards +y: the median, over pairs of points, of the turn of the segment that
    joins them (a translation moves no segment's direction, and a few wrong points spoil
    only their own pairs), over the pairs at least half the median pair distance apart
    (a short segment's direction is noise). nan for fewer than 3 points."""
    before = np.asarray(before, np.float64)
    after = np.asarray(after, np.float64)
    if before.shape != after.shape or before.ndim != 2 or before.shape[1] != 2:
        raise ValueError(f"pattern_rotation: want two [N, 2] arrays, got {before.shape} and "
                         f"{after.shape}")
    n = before.shape[0]
    if n < 3:
        return float("nan")
    i, j = np.triu_indices(n, k=1)
    a = (before[j] - before[i]) @ np.array([1.0, 1.0j])
    b = (after[j] - after[i]) @ np.array([1.0, 1.0j])
    length = np.abs(a)
    use = (length >= 0.5 * np.median(length)) & (length > 1e-9) & (np.abs(b) > 1e-9)
    if use.sum() < 3:
        return float("nan")
    return float(np.median(np.angle(b[use] / a[use])))


def moving_with_the_scene(path_px: np.ndarray, params: RotationWatchParams) -> np.ndarray:
    """Which points move with the scene rather than with the camera.

    path_px: [N] each point's path length in the image over the stage so far (pixels).
    Returns [N] bool: all True until the 90th percentile path reaches `still_after_px` (too
    little motion to tell); then False for paths below `still_fraction` of it.
    """
    path_px = np.asarray(path_px, np.float64)
    if path_px.size == 0:
        return np.zeros(0, bool)
    reference = float(np.percentile(path_px, 90))
    if reference < params.still_after_px:
        return np.ones(path_px.shape, bool)
    return path_px >= params.still_fraction * reference


def watch_rotation(state: RotationWatch, commanded_rad: float, observed_rad: float,
                   params: RotationWatchParams) -> RotationWatch | None:
    """Judge a window: `commanded_rad` the net rotation sent to the arm over it (signed, rad),
    `observed_rad` the pattern's rotation over the same frames (`pattern_rotation`; nan: not
    measured). Returns None while the window is still open (|commanded| below `after_rad`, or
    nothing measured; the caller keeps accumulating), else the new state: held when the
    points followed less than `min_ratio` of it. Once held, the state stays as it is."""
    if params.after_rad <= 0.0 or state.held:
        return state
    if abs(commanded_rad) < params.after_rad or not np.isfinite(observed_rad) \
            or not np.isfinite(commanded_rad):
        return None
    followed = observed_rad * float(np.sign(commanded_rad))
    judged = RotationWatch(abs(commanded_rad), followed, False, state.windows + 1)
    return judged._replace(held=judged.ratio() < params.min_ratio)


class WatchTrack(NamedTuple):
    """What the watch keeps across the frames of one stage (`follow_frame`).

    verdict: the last judged window (`RotationWatch`). last: the previous servoed frame,
    (phase key, capture_ns, ids [V], points [V, 2] of its visible points, the rz it asked
    for), or None. window: the open window, (phase key, ids, points of its snapshot, net rz
    sent since, rad), or None. path_px: per point id, its image path in the stage (pixels).
    """

    verdict: RotationWatch = RotationWatch()
    last: tuple | None = None
    window: tuple | None = None
    path_px: dict | None = None


def follow_frame(track: WatchTrack, key: object, capture_ns: int, ids: np.ndarray,
                 points: np.ndarray, sent_rz: float | None, max_gap_s: float,
                 params: RotationWatchParams) -> tuple[WatchTrack, bool]:
    """One servoed frame of a stage. key: the stage's phase (a new one restarts the window);
    ids [V], points [V, 2]: the visible points; sent_rz: the action-frame rz the arm was last
    sent (rad/s), or None to judge by what the servo itself asked for. Frames more than
    `max_gap_s` apart restart the window (the arm did more than one command between them).
    Returns the new track (its `last` still to be set by `servoed`) and whether this frame
    began holding the rotation."""
    path = dict(track.path_px or {})
    last, window, verdict = track.last, track.window, track.verdict
    gap_s = (capture_ns - last[1]) * 1e-9 if last is not None else 0.0
    if last is None or last[0] != key or not 0.0 < gap_s <= max_gap_s:
        return WatchTrack(verdict, last, None, path), False
    common, now_i, then_i = np.intersect1d(ids, last[2], return_indices=True)
    steps = np.linalg.norm(points[now_i] - last[3][then_i], axis=1)
    for i, step in zip(common.tolist(), steps.tolist(), strict=True):
        path[i] = path.get(i, 0.0) + step
    rate = sent_rz if sent_rz is not None else last[4]
    if window is None or window[0] != key:
        return WatchTrack(verdict, last, (key, ids, points, 0.0), path), False
    window = window[:3] + (window[3] + rate * gap_s,)
    _, then_ids, then_points, net = window
    common, now_i, then_i = np.intersect1d(ids, then_ids, return_indices=True)
    if common.size < 3:
        return WatchTrack(verdict, last, (key, ids, points, 0.0), path), False
    if abs(net) < params.after_rad:
        return WatchTrack(verdict, last, window, path), False
    scene = moving_with_the_scene(np.array([path.get(int(i), 0.0) for i in common]), params)
    observed = pattern_rotation(then_points[then_i][scene], points[now_i][scene]) \
        if scene.sum() >= 3 else float("nan")
    judged = watch_rotation(verdict, net, observed, params)
    if judged is None:
        return WatchTrack(verdict, last, window, path), False
    return WatchTrack(judged, last, (key, ids, points, 0.0), path), judged.held and not verdict.held


def servoed(track: WatchTrack, key: object, capture_ns: int, ids: np.ndarray,
            points: np.ndarray, rz: float) -> WatchTrack:
    """`track` with this frame as the previous servoed one (rz: what the servo asked for)."""
    return track._replace(last=(key, capture_ns, ids, points, float(rz)))
