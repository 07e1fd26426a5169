"""Target selection and stage progress (appendix "Controller Implementation Details", "Target
selection").

Every servo stage has two phases. Follow: at stage start pick the demo whose first frame is
nearest the current detections, servo to its frame k and advance k when the 30th percentile of
per-point errors is under 12 px. Final: servo to the visibility-weighted average of all demos'
last frame; the stage is done when that error is under 2 px, a threshold that grows x1.01 per
step so that noise cannot keep a stage from ending.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, NamedTuple

import msgspec
import numpy as np

__all__ = [
    "TargetParams",
    "DemoChoice",
    "choose_nearest_demo",
    "final_phase_target",
    "registered_final_target",
    "percentile_error_px",
    "final_threshold_px",
    "ServoProgress",
    "start_progress",
    "progress_threshold_px",
    "progress_error_percentile",
    "advance_progress",
]


class TargetParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """follow_threshold_px: advance to the next demo frame below this error (paper: 12).
    final_threshold_px: initial threshold of the final phase (paper: 2).
    final_threshold_growth: its factor per step in the final phase (paper: 1.01).
    error_percentile: which percentile of per-point errors is compared (paper: 30).
    final_error_percentile: the same for the final phase; None = `error_percentile`. The
        paper names the 30th percentile for the follow phase only; a higher one in the final
        phase also sees a scale (z) error, which barely moves the points near the centre of
        the zoom that a low percentile looks at.
    visibility_threshold: visible means visibility >= this, for demo choice.
    min_common_points: a demo needs this many points visible in both its first frame and the
        current detections to be chosen.
    follow_threshold_growth: factor per step spent on the same demo frame in the follow phase
        (paper: 1.0, a fixed 12 px). Above 1 it does for the follow phase what the paper's
        growth does for the final one: a frame whose error a noisy tracker cannot bring
        under 12 px is passed after a while instead of stalling the stage until its timeout.
    final_target: "mean" (the paper): each point's visibility-weighted mean over demos;
        "registered": the same average taken after aligning the demos' last frames by image
        similarities (`registered_final_target`). The paper's mean assumes a funnel: every
        demo ends with the object in the same place in the image. Demos that end at
        different camera yaws (a grasped object held at another angle) break it, and their
        plain mean is a shrunken, smeared pattern: the servo then stops high (a smaller
        pattern is a farther camera) and releases above the target.
    final_settle_s: an extension (paper: 0, off): the final phase also ends once its error
        has not fallen below (1 - `final_settle_improvement`) of its best for this long. A
        tracker whose live points and goals disagree by a few pixels leaves the servo at
        rest above a floor the paper's threshold (2 px, x1.01 a step) takes 15-30 s to
        grow past; this ends the wait once the arm has stopped getting closer.
    final_settle_improvement: what counts as getting closer, a fraction of the best error.
    """

    follow_threshold_px: Annotated[float, msgspec.Meta(gt=0.0)] = 12.0
    final_threshold_px: Annotated[float, msgspec.Meta(gt=0.0)] = 2.0
    final_threshold_growth: Annotated[float, msgspec.Meta(ge=1.0)] = 1.01
    error_percentile: Annotated[float, msgspec.Meta(ge=0.0, le=100.0)] = 30.0
    final_error_percentile: Annotated[float, msgspec.Meta(ge=0.0, le=100.0)] | None = None
    visibility_threshold: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.5
    min_common_points: Annotated[int, msgspec.Meta(ge=1)] = 8
    follow_threshold_growth: Annotated[float, msgspec.Meta(ge=1.0)] = 1.0
    final_target: Literal["mean", "registered"] = "mean"
    final_settle_s: Annotated[float, msgspec.Meta(ge=0.0, le=600.0)] = 0.0
    final_settle_improvement: Annotated[float, msgspec.Meta(gt=0.0, lt=1.0)] = 0.1


_DEFAULT_TARGETS = TargetParams()  # frozen: safe to share as a default


class DemoChoice(NamedTuple):
    """index: the chosen demo, or -1 when no demo shares enough visible points.
    distances: [D] mean distance in pixels over the shared visible points (inf where too few)."""

    index: int
    distances: np.ndarray


def choose_nearest_demo(
    current_points: np.ndarray,
    current_visibility: np.ndarray,
    demo_first_points: np.ndarray,
    demo_first_visibility: np.ndarray,
    params: TargetParams = _DEFAULT_TARGETS,
) -> DemoChoice:
    """The demo to follow: the lowest mean Euclidean distance between its first frame and the
    current detections, over points visible in both (mean, not sum, so that demos with more
    visible points are not penalised).

    current_points: [N, 2] px; current_visibility: [N]; demo_first_points: [D, N, 2] px;
    demo_first_visibility: [D, N].
    """
    cur = np.asarray(current_points, dtype=np.float64)
    demo = np.asarray(demo_first_points, dtype=np.float64)
    thr = params.visibility_threshold
    both = (np.asarray(demo_first_visibility) >= thr) & (
        np.asarray(current_visibility) >= thr
    )[None, :]
    both &= np.isfinite(demo).all(axis=2) & np.isfinite(cur).all(axis=1)[None, :]
    dist = np.linalg.norm(np.where(both[..., None], demo - cur[None], 0.0), axis=2)
    count = both.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = dist.sum(axis=1) / count
    mean = np.where(count >= params.min_common_points, mean, np.inf)
    if not np.isfinite(mean).any():
        return DemoChoice(-1, mean)
    return DemoChoice(int(np.argmin(mean)), mean)


def final_phase_target(
    demo_last_points: np.ndarray, demo_last_visibility: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The final-phase goal: each point's visibility-weighted mean over demos of its last-frame
    location.

    demo_last_points: [D, N, 2] px; demo_last_visibility: [D, N] in [0, 1].
    Returns (points [N, 2] float64 px, visibility [N] float64): the visibility is the mean over
    demos, so a point seen at the end of only a few demos is a weak target for point selection.
    A point no demo sees gets NaN coordinates and visibility 0.
    """
    pts = np.asarray(demo_last_points, dtype=np.float64)
    w = np.asarray(demo_last_visibility, dtype=np.float64)
    w = np.where(np.isfinite(w) & np.isfinite(pts).all(axis=2), np.clip(w, 0.0, 1.0), 0.0)
    total = w.sum(axis=0)
    safe = np.where(total > 0, total, 1.0)
    mean = (np.where(w[..., None] > 0, pts, 0.0) * w[..., None]).sum(axis=0) / safe[:, None]
    mean[total <= 0] = np.nan
    return mean, w.mean(axis=0)


def registered_final_target(
    demo_last_points: np.ndarray, demo_last_visibility: np.ndarray, min_common: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """The final-phase goal as one consistent configuration: the demos' last frames aligned to
    each other by image similarities, averaged, and put at the demos' mean pose.

    demo_last_points: [D, N, 2] px; demo_last_visibility: [D, N] in [0, 1].
    The demo seeing most points is the reference; every demo sharing at least `min_common`
    visible points with it is mapped onto it by the least-squares similarity of the shared
    points; the visibility-weighted mean of the mapped points is the shape; the shape is
    mapped back by the mean of the inverse similarities (log-scale, angle and translation
    averaged). With identical poses this is the plain mean. Demos sharing too few points are
    left out. Returns (points [N, 2], visibility [N]) like `final_phase_target`.
    """
    pts = np.asarray(demo_last_points, dtype=np.float64)
    w = np.asarray(demo_last_visibility, dtype=np.float64)
    w = np.where(np.isfinite(w) & np.isfinite(pts).all(axis=2), np.clip(w, 0.0, 1.0), 0.0)
    seen = w >= 0.5
    ref = int(np.argmax(seen.sum(axis=1)))
    if seen[ref].sum() < min_common:
        return final_phase_target(pts, w)
    centre = pts[ref, seen[ref]].mean(axis=0)
    mapped = np.zeros_like(pts)
    weights = np.zeros_like(w)
    inverse_k, inverse_centre = [], []
    for d in range(pts.shape[0]):
        common = seen[d] & seen[ref]
        if common.sum() < min_common:
            continue
        # demo d -> ref: y = k (x - ca) + cb
        k, ca, cb = fit_similarity(pts[d, common], pts[ref, common])
        mapped[d] = apply_similarity(k, ca, cb, pts[d])
        weights[d] = w[d]
        # ref -> demo d: x = (y - centre) / k + t, t = where demo d has ref's centre.
        inverse_k.append(1.0 / k)
        inverse_centre.append(_to_xy((centre - cb) @ np.array([1.0, 1j]) / k) + ca)
    shape, _ = final_phase_target(mapped, weights)
    inv = np.array(inverse_k)
    k_mean = math.exp(float(np.mean(np.log(np.abs(inv))))) * np.exp(
        1j * float(np.angle(np.mean(np.exp(1j * np.angle(inv))))))
    goal = _to_xy((shape - centre) @ np.array([1.0, 1j]) * k_mean) + np.mean(inverse_centre, axis=0)
    return goal, w.mean(axis=0)


def _to_xy(z: np.ndarray | complex) -> np.ndarray:
    z = np.asarray(z)
    return np.stack([z.real, z.imag], axis=-1)


def fit_similarity(src: np.ndarray, dst: np.ndarray) -> tuple[complex, np.ndarray, np.ndarray]:
    """Least-squares similarity src -> dst ([M, 2] each) as dst ~ k (src - ca) + cb with k
    complex (scale and angle): returns (k, ca, cb)."""
    ca, cb = src.mean(axis=0), dst.mean(axis=0)
    za = (src - ca) @ np.array([1.0, 1j])
    zb = (dst - cb) @ np.array([1.0, 1j])
    denom = float(np.vdot(za, za).real)
    k = complex(np.vdot(za, zb) / denom) if denom > 1e-12 else 1.0 + 0j
    return k, ca, cb


def apply_similarity(k: complex, ca: np.ndarray, cb: np.ndarray, points: np.ndarray) -> np.ndarray:
    """[M, 2] `points` [M, 2] mapped by the similarity (k, ca, cb) of `fit_similarity`."""
    return _to_xy((points - ca) @ np.array([1.0, 1j]) * k) + cb


def percentile_error_px(
    current_points: np.ndarray, target_points: np.ndarray, mask: np.ndarray, percentile: float
) -> float:
    """The `percentile`-th percentile of per-point pixel distances over `mask` ([N] bool);
    inf when the mask is empty (no evidence of progress)."""
    if not np.any(mask):
        return math.inf
    d = np.linalg.norm(np.asarray(current_points)[mask] - np.asarray(target_points)[mask], axis=1)
    return float(np.percentile(d, percentile))


def final_threshold_px(steps_in_final: int, params: TargetParams = _DEFAULT_TARGETS) -> float:
    """2 px x 1.01^steps: the final-phase termination threshold after `steps_in_final` steps."""
    return params.final_threshold_px * params.final_threshold_growth ** int(steps_in_final)


def follow_threshold_px(steps_on_frame: int, params: TargetParams = _DEFAULT_TARGETS) -> float:
    """12 px x growth^steps: the follow-phase threshold after `steps_on_frame` steps on the
    same demo frame (growth 1 in the paper)."""
    return params.follow_threshold_px * params.follow_threshold_growth ** int(steps_on_frame)


class ServoProgress(NamedTuple):
    """Where a servo stage is in its two phases (the stage machine's and the servo bench's
    one account of it).

    phase: "follow" (servo to demo frame `frame_index`) or "final" (to the final target).
    frame_steps: steps spent on the current follow frame (its threshold's exponent).
    final_steps: steps spent in the final phase (its threshold's exponent).
    """

    phase: Literal["follow", "final"]
    frame_index: int = 0
    frame_steps: int = 0
    final_steps: int = 0


def start_progress(num_frames: int) -> ServoProgress:
    """The progress when a demo has just been chosen: follow its frames from frame 0, or
    straight to the final phase when the segment has a single frame."""
    return ServoProgress("follow" if num_frames > 1 else "final")


def progress_threshold_px(progress: ServoProgress,
                          params: TargetParams = _DEFAULT_TARGETS) -> float:
    """The error under which this step counts as reaching its goal."""
    if progress.phase == "follow":
        return follow_threshold_px(progress.frame_steps, params)
    return final_threshold_px(progress.final_steps, params)


def progress_error_percentile(progress: ServoProgress,
                              params: TargetParams = _DEFAULT_TARGETS) -> float:
    """Which percentile of the per-point errors this phase compares with its threshold."""
    if progress.phase == "final" and params.final_error_percentile is not None:
        return params.final_error_percentile
    return params.error_percentile


def advance_progress(progress: ServoProgress, met: bool, num_frames: int
                     ) -> tuple[ServoProgress, bool]:
    """One evaluated step: `met` says the error was under `progress_threshold_px` (and any
    other gate, such as the force band, held). Returns (the next progress, stage done).

    Follow: a met frame advances k; reaching the segment's last frame (k = num_frames - 1,
    whose goal the final target replaces) enters the final phase. Final: met ends the stage.
    Unmet steps grow the current threshold's exponent.
    """
    if progress.phase == "follow":
        if not met:
            return progress._replace(frame_steps=progress.frame_steps + 1), False
        k = progress.frame_index + 1
        if k >= num_frames - 1:
            return ServoProgress("final", frame_index=k), False
        return ServoProgress("follow", frame_index=k), False
    if met:
        return progress, True
    return progress._replace(final_steps=progress.final_steps + 1), False
