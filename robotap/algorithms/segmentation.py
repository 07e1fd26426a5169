"""Temporal segmentation and alignment of demonstrations.

Paper, Sec. "Temporal and Spatial Decomposition" and Appendix "Extracting motion from
demonstrations": events where the gripper opening crosses the task's `gripper_open`, or the
normalised vertical force crosses 0.5; every demo must have the same events in the same order;
each segment is resampled along distance travelled (the motion metric
t_m = ||v_ee||^2 / 0.04 + ||v_fingers||^2 / 0.5) into a fixed-length block; and constant-motion
primitives are found after grasps and releases where all demos move alike.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Annotated, Literal

import msgspec
import numpy as np
from scipy.ndimage import gaussian_filter1d, maximum_filter1d

EventKind = Literal["grasp", "release", "contact_start", "contact_end"]


class SegmentationParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Settings of the segmentation that are the same for every task (paper's values).

    force_smoothing_variance: variance of the Gaussian that smooths the vertical force, s^2
        (the paper's "variance of 2.5 seconds"; we read it as sigma^2 = 2.5 s^2).
    force_window: width of the centred window of the local force maximum, s.
    force_crossing: the level of the normalised force that marks a force event.
    ee_speed_scale: t_m divides ||v_ee||^2 (m^2/s^2) by this.
    finger_speed_scale: t_m divides ||v_fingers||^2 by this.
    block_length: samples per aligned segment.
    std_factor, max_factor: a constant motion needs v_min > std_factor * v_std and
        v_min > max_factor * v_max.
    """

    force_smoothing_variance: Annotated[float, msgspec.Meta(gt=0.0)] = 2.5
    force_window: Annotated[float, msgspec.Meta(gt=0.0)] = 5.0
    force_crossing: Annotated[float, msgspec.Meta(gt=0.0, lt=1.0)] = 0.5
    ee_speed_scale: Annotated[float, msgspec.Meta(gt=0.0)] = 0.04
    finger_speed_scale: Annotated[float, msgspec.Meta(gt=0.0)] = 0.5
    block_length: Annotated[int, msgspec.Meta(ge=2, le=100_000)] = 100
    std_factor: Annotated[float, msgspec.Meta(ge=0.0)] = 0.5
    max_factor: Annotated[float, msgspec.Meta(ge=0.0)] = 0.03


@dataclass(frozen=True)
class DemoSignals:
    """The proprioceptive signals of one demo, all sampled at the camera frames.

    rate_hz: frames per second.
    gripper_opening: [T] float, task units (the task's `gripper_open` is in the same units).
    force_z: [T] float, N, vertical force at the wrist (None if the demo has no F/T sensor).
    ee_velocity: [T, 3] float, m/s, end-effector linear velocity.
    finger_velocity: [T] or [T, F] float, rate of change of the opening (units/s).
    """

    rate_hz: float
    gripper_opening: np.ndarray
    ee_velocity: np.ndarray
    finger_velocity: np.ndarray
    force_z: np.ndarray | None = None


class Event(msgspec.Struct, frozen=True):
    """A temporal event: `frame` is the first frame after the crossing."""

    frame: int
    kind: EventKind


class Segment(msgspec.Struct, frozen=True):
    """Frames [start, end) of one demo between two events.

    after: the event that starts it (None for the first segment).
    in_contact: the segment lies inside a force phase (between contact_start and contact_end).
    """

    start: int
    end: int
    after: EventKind | None
    in_contact: bool


class SegmentCountMismatch(ValueError):
    """Demos disagree on their events; `names` are the demos that differ from the majority."""

    def __init__(self, message: str, names: list[str]):
        super().__init__(message)
        self.names = names


def _crossings(above: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frames where a boolean signal turns on and where it turns off (first frame after)."""
    change = np.diff(above.astype(np.int8))
    return np.flatnonzero(change > 0) + 1, np.flatnonzero(change < 0) + 1


def gripper_events(opening: np.ndarray, gripper_open: float) -> list[Event]:
    """Grasp (opening falls below `gripper_open`) and release (rises above) events.

    opening: [T] float, the gripper opening; gripper_open: the task's threshold, same units.
    """
    opening = np.asarray(opening, dtype=np.float64)
    if opening.ndim != 1:
        raise ValueError(f"gripper opening must be [T]; got shape {opening.shape}")
    opened, closed = _crossings(opening > gripper_open)
    events = [Event(int(f), "release") for f in opened] + [Event(int(f), "grasp") for f in closed]
    return sorted(events, key=lambda e: e.frame)


def normalised_force(
    force_z: np.ndarray, rate_hz: float, max_force: float, params: SegmentationParams
) -> np.ndarray:
    """f_norm = f / max(f_threshold, f_local_max) of the smoothed vertical force magnitude.

    force_z: [T] float, N; rate_hz: samples per second; max_force: the task's "Max force", N.
    Returns [T] in [0, 1]: near 0 while no force is applied (f << max_force), reaching 1 at
    each local maximum of a real contact.
    """
    force_z = np.asarray(force_z, dtype=np.float64)
    if force_z.ndim != 1:
        raise ValueError(f"force_z must be [T]; got shape {force_z.shape}")
    sigma = np.sqrt(params.force_smoothing_variance) * rate_hz
    smooth = gaussian_filter1d(np.abs(force_z), sigma, mode="nearest")
    window = max(1, int(round(params.force_window * rate_hz)))
    local_max = maximum_filter1d(smooth, window, mode="nearest")
    return smooth / np.maximum(max_force, local_max)


def force_events(
    force_z: np.ndarray, rate_hz: float, max_force: float, params: SegmentationParams
) -> list[Event]:
    """Contact start / end where the normalised force crosses `params.force_crossing` (0.5)."""
    f_norm = normalised_force(force_z, rate_hz, max_force, params)
    rises, falls = _crossings(f_norm > params.force_crossing)
    events = [Event(int(f), "contact_start") for f in rises]
    events += [Event(int(f), "contact_end") for f in falls]
    return sorted(events, key=lambda e: e.frame)


def demo_events(
    demo: DemoSignals, gripper_open: float, max_force: float, params: SegmentationParams
) -> list[Event]:
    """All events of one demo in time order (gripper and, if measured, force)."""
    events = gripper_events(demo.gripper_opening, gripper_open)
    if demo.force_z is not None:
        events += force_events(demo.force_z, demo.rate_hz, max_force, params)
    return sorted(events, key=lambda e: (e.frame, e.kind))


def segments_from_events(events: Sequence[Event], num_frames: int) -> list[Segment]:
    """Cut [0, num_frames) at the events; empty segments (two events on one frame) vanish."""
    segments: list[Segment] = []
    start, after, contact = 0, None, False
    for event in [*events, None]:
        end = num_frames if event is None else event.frame
        if end > start:
            segments.append(Segment(start, end, after, contact))
        if event is not None:
            start, after = max(start, end), event.kind
            contact = {"contact_start": True, "contact_end": False}.get(event.kind, contact)
    return segments


def segment_demos(
    demos: Mapping[str, DemoSignals],
    gripper_open: float,
    max_force: float,
    params: SegmentationParams | None = None,
) -> dict[str, list[Segment]]:
    """Segment every demo; all must agree on the sequence of event kinds.

    demos: demo name -> signals. Returns demo name -> segments (same count and kinds for all).
    Raises SegmentCountMismatch naming each demo whose events differ from the majority's
    (a demo is never dropped silently).
    """
    params = params or SegmentationParams()
    if not demos:
        raise ValueError("no demos to segment")
    kinds: dict[str, tuple[str, ...]] = {}
    result: dict[str, list[Segment]] = {}
    for name, demo in demos.items():
        segments = segments_from_events(
            demo_events(demo, gripper_open, max_force, params), len(demo.gripper_opening)
        )
        result[name] = segments
        kinds[name] = tuple(str(s.after) for s in segments)
    votes: dict[tuple[str, ...], int] = {}
    for k in kinds.values():
        votes[k] = votes.get(k, 0) + 1
    majority = max(votes, key=lambda k: votes[k])
    odd = sorted(name for name, k in kinds.items() if k != majority)
    if odd:
        details = "; ".join(
            f"{name}: {len(kinds[name])} segments after {list(kinds[name][1:])}" for name in odd
        )
        raise SegmentCountMismatch(
            f"demos disagree on their segments: {votes[majority]} of {len(demos)} have "
            f"{len(majority)} segments after {list(majority[1:])}, but {details}",
            odd,
        )
    return result


def motion_metric(
    ee_velocity: np.ndarray, finger_velocity: np.ndarray, params: SegmentationParams | None = None
) -> np.ndarray:
    """t_m = ||v_ee||^2 / 0.04 + ||v_fingers||^2 / 0.5 per frame.

    ee_velocity: [T, 3] m/s; finger_velocity: [T] or [T, F]. Returns [T] float.
    """
    params = params or SegmentationParams()
    ee = np.asarray(ee_velocity, dtype=np.float64)
    fingers = np.asarray(finger_velocity, dtype=np.float64).reshape(len(ee), -1)
    if ee.ndim != 2 or ee.shape[1] != 3:
        raise ValueError(f"ee_velocity must be [T, 3]; got shape {ee.shape}")
    return (ee**2).sum(1) / params.ee_speed_scale + (fingers**2).sum(1) / params.finger_speed_scale


def align_segment(metric: np.ndarray, start: int, end: int, length: int) -> np.ndarray:
    """Frame positions [length] (fractional) evenly spaced along the motion in [start, end).

    metric: [T] per-frame t_m. The cumulative motion runs from frame `start` to `end - 1`;
    sample j sits where it reaches j / (length - 1) of the total, by linear interpolation.
    A segment without motion is sampled evenly in time.
    """
    if not 0 <= start < end <= len(metric):
        raise ValueError(f"segment [{start}, {end}) outside the demo's {len(metric)} frames")
    frames = np.arange(start, end, dtype=np.float64)
    if end - start == 1:
        return np.full(length, float(start))
    # Motion between frame t and t+1 counts the mean of both frames' t_m.
    step = 0.5 * (metric[start : end - 1] + metric[start + 1 : end])
    total = step.sum()
    if total <= 0:
        return np.linspace(start, end - 1, length)
    # A tiny share of time keeps the cumulative curve strictly increasing through pauses.
    step = step + 1e-9 * total
    cumulative = np.r_[0.0, np.cumsum(step)]
    return np.interp(np.linspace(0.0, cumulative[-1], length), cumulative, frames)


def resample(values: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Linear interpolation of values [T, ...] at fractional frame positions [L] -> [L, ...]."""
    values = np.asarray(values)
    lo = np.clip(np.floor(positions).astype(np.int64), 0, len(values) - 1)
    hi = np.minimum(lo + 1, len(values) - 1)
    w = (positions - lo).reshape(-1, *([1] * (values.ndim - 1)))
    return (1 - w) * values[lo] + w * values[hi]


class ConstantMotion(msgspec.Struct, frozen=True):
    """A motion all demos share after a grasp or release (aligned samples [start, end)).

    velocity: [3] m/s, the demos' mean end-effector velocity over the run.
    duration: s, the demos' mean real time of the run.
    """

    start: int
    end: int
    velocity: tuple[float, float, float]
    duration: float


def constant_motion(
    aligned_velocity: np.ndarray,
    positions: np.ndarray,
    rate_hz: Sequence[float],
    v_max: float,
    params: SegmentationParams | None = None,
) -> ConstantMotion | None:
    """The run of aligned samples, from the start of a segment, where all demos move alike.

    aligned_velocity: [D, L, 3] m/s, each demo's end-effector velocity at its aligned samples.
    positions: [D, L] fractional frames of those samples (for the duration).
    rate_hz: [D] frames per second of each demo.
    v_max: the largest speed reached in the demos, m/s.
    At sample t, with v_z the vertical velocity signed so that the demos' first significant
    vertical motion in the segment (median across demos above 0.03 v_max) is positive:
    reliable when v_min^t > 0.5 v_std^t and v_min^t > 0.03 v_max (v_min, v_std across demos).
    Returns the first contiguous reliable run, or None.
    """
    params = params or SegmentationParams()
    v = np.asarray(aligned_velocity, dtype=np.float64)
    if v.ndim != 3 or v.shape[2] != 3:
        raise ValueError(f"aligned_velocity must be [D, L, 3]; got shape {v.shape}")
    # The primitive is the motion that opens the segment (the lift after a grasp), so its
    # direction comes from the segment's start. Signing by the whole segment's median missed a
    # lift that is followed by a longer descent (press_slide: lift, then down to the board).
    median_z = np.median(v[..., 2], axis=0)
    significant = np.flatnonzero(np.abs(median_z) > params.max_factor * v_max)
    first = median_z[significant[0]] if significant.size else 1.0
    vz = v[..., 2] * (1.0 if first >= 0 else -1.0)
    v_min, v_std = vz.min(0), vz.std(0)
    reliable = (v_min > params.std_factor * v_std) & (v_min > params.max_factor * v_max)
    if not reliable.any():
        return None
    start = int(np.argmax(reliable))
    stop = np.flatnonzero(~reliable[start:])
    end = start + (int(stop[0]) if stop.size else len(reliable) - start)
    mean_velocity = v[:, start:end].mean((0, 1))
    pos = np.asarray(positions, dtype=np.float64)
    rates = np.asarray(rate_hz, dtype=np.float64)
    duration = float(np.mean((pos[:, end - 1] - pos[:, start]) / rates))
    return ConstantMotion(start, end, tuple(float(x) for x in mean_velocity), duration)
