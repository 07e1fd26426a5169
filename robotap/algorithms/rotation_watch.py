"""Whether the tracked points turn when the camera does: the servo's rotation held back when
they do not.

Why: the law's rz comes from the rotation between the live points and their goals. On an
object that looks the same turned (a round peg's rim) a point tracker cannot see the object
turn: its points slide along the outline and keep their places in the image while the camera
turns under them. The fitted rotation error then never shrinks, and the servo turns the camera
at its gain for as long as the stage lasts (insert, classical tracker: 4-5 rad over a 30 s
follow phase with the lateral error held at 15-25 px). Commanding a rotation the points cannot
confirm is commanding blind. So the servo compares what it commanded with what the points did:
the image rotation of the live pattern about its centroid between successive frames, against
the rotation the same commands give the pattern (by the Jacobian's rz column, +rz turns points
from +u towards +v, so one radian commanded is one radian of pattern rotation). Once the
commands add up to `after_rad` while the points followed less than `min_ratio` of them, the
rotation is not observable through these points and the servo stops commanding it for the rest
of the stage. Translation and zoom are unaffected (J-perp decouples them from rz).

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
           "moving_with_the_scene"]


class RotationWatchParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """after_rad: commanded rotation (the sum of |rz| dt since the stage began) after which the
    response is judged; 0 turns the watch off (the paper's controller). min_ratio: the points'
    rotation along the commanded one, as a fraction of it, below which rotation is held.
    still_fraction, still_after_px: once the stage's points have moved `still_after_px` (the
    90th percentile of their path lengths in the image), a point whose path is shorter than
    `still_fraction` of that rides with the camera and is left out (`moving_with_the_scene`)."""

    after_rad: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 0.0
    min_ratio: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.3
    still_fraction: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.2
    still_after_px: Annotated[float, msgspec.Meta(gt=0.0)] = 10.0


class RotationWatch(NamedTuple):
    """Per-stage state. commanded_rad: sum of the commanded rotation steps' magnitudes (rad);
    followed_rad: sum of the live pattern's measured rotation over the same steps, each signed
    along its step's command (rad; a pattern that turns with the commands adds up to about
    `commanded_rad`, one that stays put to about 0); held: rotation no longer commanded."""

    commanded_rad: float = 0.0
    followed_rad: float = 0.0
    held: bool = False

    def ratio(self) -> float:
        """The points' rotation along the commanded one, per radian commanded (nan before any).
        Signed per step, so a command that changes direction is judged step by step."""
        if self.commanded_rad <= 0.0:
            return float("nan")
        return self.followed_rad / self.commanded_rad


def pattern_rotation(before: np.ndarray, after: np.ndarray) -> float:
    """The least-squares rotation (rad) of the point pattern `before` [N, 2] onto `after`
    [N, 2] about their centroids, positive from +x towards +y. nan for fewer than 3 points or
    a pattern with no extent (the angle is then undefined)."""
    before = np.asarray(before, np.float64)
    after = np.asarray(after, np.float64)
    if before.shape != after.shape or before.ndim != 2 or before.shape[1] != 2:
        raise ValueError(f"pattern_rotation: want two [N, 2] arrays, got {before.shape} and "
                         f"{after.shape}")
    if before.shape[0] < 3:
        return float("nan")
    a = (before - before.mean(axis=0)) @ np.array([1.0, 1.0j])
    b = (after - after.mean(axis=0)) @ np.array([1.0, 1.0j])
    k = np.vdot(a, b)  # sum conj(a) b: its angle is the rotation that best maps a onto b
    if abs(k) <= 1e-12 * max(1.0, float(np.vdot(a, a).real)):
        return float("nan")
    return float(np.angle(k))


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
                   params: RotationWatchParams) -> RotationWatch:
    """One step: `commanded_rad` the rotation the last command asked for over the step (rz
    times the time between the two frames), `observed_rad` the pattern's rotation between them
    (`pattern_rotation` in normalised image coordinates; nan: not measured, the step is
    skipped). Returns the new state; once held, it stays held."""
    if params.after_rad <= 0.0 or state.held or not np.isfinite(observed_rad) \
            or not np.isfinite(commanded_rad):
        return state
    state = RotationWatch(state.commanded_rad + abs(commanded_rad),
                          state.followed_rad + observed_rad * float(np.sign(commanded_rad)),
                          False)
    if state.commanded_rad >= params.after_rad and state.ratio() < params.min_ratio:
        return state._replace(held=True)
    return state
