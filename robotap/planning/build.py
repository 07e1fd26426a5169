"""Build a motion plan from demos (paper, "Approach" steps 1-3).

    demos --dense tracking--> tracks of N query points in every demo
          --temporal segmentation (gripper / force events)--> segments shared by all demos
          --alignment (resampling along distance travelled)--> fixed-length blocks
          --active point selection (per servo segment)--> the points each stage servoes on
          --> MotionPlan (servo, gripper, force and constant-motion stages)

The selection step is pluggable: `paper` (the paper's heuristics plus clustering votes,
`robotap.algorithms.active_points`) or `ground_truth` (simulation only: points on the body
the stage moves, from the sim's ground truth; a reference to measure `paper` against).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import msgspec
import numpy as np

from robotap.algorithms.active_points import PlanThresholds
from robotap.algorithms.clustering.fit import ClusterParams
from robotap.demo_format import Demo, read_demo
from robotap.motion_plan import (
    ConstantMotionStage,
    GripperStage,
    MotionPlan,
    ServoStage,
    Stage,
    make_servo_segment,
)
from robotap.planning.dense_tracking import (
    DenseTrackingParams,
    DenseTracks,
    merge_dense,
    track_demos,
)
from robotap.tracking.protocol import Tracker, subset_features

if TYPE_CHECKING:
    from robotap.config import RuntimeConfig


class PlanningSection(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The `[planning]` table.

    gripper_open: normalised opening below which the gripper counts as closed (the paper's
        per-task "Gripper open").
    resample_frames: length of the fixed block each servo segment is resampled to.
    selection: how active points are chosen (see the module docstring).
    max_points: at most this many active points per stage (the paper: 128).
    min_points: fewer than this after selection is an error naming the stage.
    lift_s: duration of the constant-motion primitive after a grasp or release (0: none).
    """

    dense: DenseTrackingParams = DenseTrackingParams()
    gripper_open: Annotated[float, msgspec.Meta(gt=0.0, lt=1.0)] = 0.75
    resample_frames: Annotated[int, msgspec.Meta(ge=2, le=500)] = 40
    selection: Literal["paper", "ground_truth"] = "paper"
    max_points: Annotated[int, msgspec.Meta(ge=8, le=256)] = 128
    min_points: Annotated[int, msgspec.Meta(ge=1)] = 12
    seed: int = 0
    cache_dir: str = "cache/tracks"
    # paper selection: the clustering and the thresholds (None: picked automatically from
    # the distribution of each thresholded quantity; or a preset of the paper's table).
    max_clusters: Annotated[int, msgspec.Meta(ge=1, le=16)] = 6
    cluster: ClusterParams = ClusterParams()
    thresholds: PlanThresholds | None = None
    # Extra queries inside the active object's region where its points are scarce
    # (`densify_queries`); 0 disables.
    densify_points: Annotated[int, msgspec.Meta(ge=0, le=20000)] = 384
    densify_below: Annotated[int, msgspec.Meta(ge=1)] = 24
    # ground_truth selection: keep body points visible in at least this fraction of frames.
    gt_min_visibility: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.25


class PlanBuildError(ValueError):
    """The demos cannot make a plan (disagreeing segments, too few active points, ...)."""


@dataclass
class Segment:
    """Frames [start, end) of one demo that belong to one stage of the plan."""

    start: int
    end: int


@dataclass
class Segmentation:
    """kinds: the stage kind after each boundary ("servo" segments alternate with gripper
    events); segments[d][s]: demo d's frames of servo segment s; events[s]: the gripper action
    ("close"/"open") that ends servo segment s (None for the last one)."""

    segments: list[list[Segment]]
    events: list[str | None]


def gripper_segmentation(demos: list[Demo], names: list[str], gripper_open: float) -> Segmentation:
    """Servo segments between the frames where the gripper opening crosses `gripper_open`.
    All demos must show the same sequence of gripper events; a demo that does not is named."""
    per_demo = []
    for demo in demos:
        closed = demo.array("gripper_opening") < gripper_open
        change = np.flatnonzero(np.diff(closed.astype(np.int8))) + 1
        events = ["close" if closed[i] else "open" for i in change]
        per_demo.append((change, events))
    reference = per_demo[0][1]
    bad = [n for n, (_, ev) in zip(names, per_demo, strict=True) if ev != reference]
    if bad:
        detail = "; ".join(f"{n}: {ev}" for n, (_, ev) in zip(names, per_demo, strict=True))
        raise PlanBuildError(f"demos disagree on their gripper events ({detail}); "
                             f"demos {bad} differ from {names[0]}")
    segments = []
    for demo, (change, _) in zip(demos, per_demo, strict=True):
        bounds = [0, *change.tolist(), len(demo)]
        segments.append([Segment(bounds[i], bounds[i + 1]) for i in range(len(bounds) - 1)])
    return Segmentation(segments, [*reference, None])


def motion_metric(demo: Demo) -> np.ndarray:
    """[T] the paper's per-step motion metric ||v_ee||^2 / 0.04 + ||v_fingers||^2 / 0.5."""
    v = demo.array("ee_velocity")[:, :3]
    width = demo.array("gripper_width").astype(np.float64)
    hz = demo.metadata.control_hz
    v_fingers = np.gradient(width) * hz
    return (v ** 2).sum(axis=1) / 0.04 + v_fingers ** 2 / 0.5


def resample_indices(metric: np.ndarray, start: int, end: int, count: int) -> np.ndarray:
    """[count] fractional frame indices in [start, end - 1], evenly spaced along the distance
    travelled (cumulative sqrt of the motion metric), so static phases are not oversampled."""
    if end - start < 2:
        return np.full(count, float(start))
    speed = np.sqrt(np.maximum(metric[start:end - 1], 0.0)) + 1e-3
    s = np.concatenate([[0.0], np.cumsum(speed)])
    targets = np.linspace(0.0, s[-1], count)
    return start + np.interp(targets, s, np.arange(end - start, dtype=np.float64))


def interpolate_tracks(tracks: np.ndarray, visible: np.ndarray, at: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """tracks [N, T, 2], visible [N, T] at fractional frames `at` [L] -> [L, N, 2], [L, N]."""
    i0 = np.floor(at).astype(int)
    i1 = np.minimum(i0 + 1, tracks.shape[1] - 1)
    w = (at - i0)[None, :, None]
    pts = (1 - w) * tracks[:, i0] + w * tracks[:, i1]
    vis = np.minimum(visible[:, i0], visible[:, i1])
    return pts.transpose(1, 0, 2).astype(np.float32), vis.T.astype(np.float32)


# A selector gets the resampled blocks of one servo segment, [D, L, N, 2] and [D, L, N], plus
# its index, and returns the indices of the active points.
Selector = Callable[[np.ndarray, np.ndarray, int], np.ndarray]


@dataclass
class PlanSegments:
    """The temporal decomposition, independent of the tracked points: the gripper events, the
    frames of each servo segment per demo (after any lift primitive), its resampling, and
    the lift primitives that follow each gripper event."""

    segmentation: Segmentation
    frames: list[list[Segment]]       # [segment][demo]
    resampled: list[list[np.ndarray]]  # [segment][demo] -> [L] fractional frame indices
    lifts: list[ConstantMotionStage | None]  # [segment]: the primitive starting it


def plan_segments(demos: list[Demo], names: list[str], params: PlanningSection) -> PlanSegments:
    seg = gripper_segmentation(demos, names, params.gripper_open)
    n = len(seg.events)
    frames: list[list[Segment]] = []
    resampled: list[list[np.ndarray]] = []
    lifts: list[ConstantMotionStage | None] = [None] * n
    for s in range(n):
        skip = 0
        if s > 0:
            lift = _lift_primitive(demos, seg, s, f"lift {s}")
            if lift is not None:
                lifts[s], skip = lift
        parts = []
        for d in range(len(demos)):
            part = seg.segments[d][s]
            parts.append(Segment(min(part.start + skip, part.end - 1), part.end))
        frames.append(parts)
        resampled.append([resample_indices(motion_metric(demo), part.start, part.end,
                                           params.resample_frames)
                          for demo, part in zip(demos, parts, strict=True)])
    return PlanSegments(seg, frames, resampled, lifts)


def segment_blocks(segments: PlanSegments, dense: DenseTracks, s: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Servo segment s of every demo, resampled: tracks [D, L, N, 2], visibility [D, L, N]."""
    blocks = [interpolate_tracks(dense.tracks[d], dense.visible[d], at)
              for d, at in enumerate(segments.resampled[s])]
    return np.stack([b[0] for b in blocks]), np.stack([b[1] for b in blocks])


def densify_queries(demos: list[Demo], segments: PlanSegments, dense: DenseTracks,
                    select: Selector, params: PlanningSection) -> np.ndarray:
    """Extra query points [M, 4] (demo, t, y, x) where a stage's active points are scarce.

    Uniform sampling puts few points on an object seen from far away (at the start of a
    reach it covers a small part of the image), and a tracker that does not match across
    large scale changes then finds too few of the close-up points there. This samples
    `densify_points` new queries inside the region the first-pass active points occupy, on
    the frames where fewer than `densify_below` of them are visible.
    """
    rng = np.random.default_rng(params.seed + 7)
    wanted: list[tuple[int, int, np.ndarray]] = []  # (demo, frame, box x0 y0 x1 y1)
    for s in range(len(segments.frames)):
        tracks, visible = segment_blocks(segments, dense, s)
        chosen = np.asarray(select(tracks, visible, s), dtype=np.int64)
        if chosen.size < 3:
            continue
        for d, part in enumerate(segments.frames[s]):
            for t in range(part.start, part.end, 2):
                vis = dense.visible[d][chosen, t] > 0.5
                if 3 <= vis.sum() < params.densify_below:
                    xy = dense.tracks[d][chosen[vis], t]
                    lo, hi = xy.min(axis=0), xy.max(axis=0)
                    pad = 0.25 * (hi - lo) + 4.0
                    wanted.append((d, t, np.concatenate([lo - pad, hi + pad])))
    if not wanted or params.densify_points == 0:
        return np.zeros((0, 4))
    pick = rng.choice(len(wanted), size=params.densify_points, replace=True)
    h, w = demos[0].frames.shape[1:3]
    rows = []
    for i in pick:
        d, t, (x0, y0, x1, y1) = wanted[i]
        x = float(np.clip(rng.uniform(x0, x1), 0, w - 1))
        y = float(np.clip(rng.uniform(y0, y1), 0, h - 1))
        rows.append((d, t, y, x))
    return np.asarray(rows, dtype=np.float64)


def build_plan(demos: list[Demo], names: list[str], dense: DenseTracks, tracker: Tracker,
               params: PlanningSection, select: Selector, task_name: str,
               task_config: dict | None = None,
               segments: PlanSegments | None = None) -> MotionPlan:
    segments = segments or plan_segments(demos, names, params)
    seg = segments.segmentation
    h, w = demos[0].frames.shape[1:3]
    stages: list[Stage] = []
    n_segments = len(seg.events)
    for s in range(n_segments):
        if segments.lifts[s] is not None:
            stages.append(segments.lifts[s])
        tracks, visible = segment_blocks(segments, dense, s)
        chosen = np.asarray(select(tracks, visible, s), dtype=np.int64)
        event = seg.events[s]
        stage_name = _stage_name(s, event, n_segments)
        if chosen.size < params.min_points:
            if s == n_segments - 1:
                # The retreat after the last release often has nothing to servo on: the plan
                # ends with the release (and its lift primitive).
                break
            raise PlanBuildError(f"servo stage {s} ({stage_name}): only {chosen.size} active "
                                 f"points (need {params.min_points})")
        if chosen.size > params.max_points:
            chosen = _spread_sample(chosen, dense.queries, params.max_points, params.seed + s)
        stages.append(ServoStage(name=stage_name, segment=make_servo_segment(
            subset_features(dense.features, chosen), tracks[:, :, chosen], visible[:, :, chosen],
            (h, w), point_ids=chosen.astype(np.int32), demo_names=names)))
        if event is not None:
            # Close fully (the fingers stop on the object); open as wide as the demos did.
            target = 0.0 if event == "close" else max(
                float(demo.array("gripper_width").max()) for demo in demos)
            stages.append(GripperStage(name=f"{event} gripper", action=event,
                                       target_width_m=target))
    return MotionPlan(task_name=task_name, task_config=task_config or {},
                      tracker_backend=tracker.name, tracker_fingerprint=tracker.fingerprint(),
                      stages=stages, demo_names=names,
                      notes={"selection": params.selection,
                             "points_tracked": str(dense.features.count)})


def _spread_sample(chosen: np.ndarray, queries: np.ndarray, k: int, seed: int) -> np.ndarray:
    """k of `chosen`, reproducibly, spread over the query frames: a plain random draw keeps
    few of the rare far-away points, and those are what the start of a reach servoes on."""
    rng = np.random.default_rng(seed)
    order = chosen[np.lexsort((rng.random(chosen.size), queries[chosen, 1], queries[chosen, 0]))]
    take = np.linspace(0, order.size - 1, k).round().astype(int)
    return np.sort(order[np.unique(take)])


def _stage_name(s: int, event: str | None, n: int) -> str:
    if event == "close":
        return f"reach {s}"
    if event == "open":
        return f"place {s}"
    return f"finish {s}"


def _lift_primitive(demos: list[Demo], seg: Segmentation, s: int, name: str
                    ) -> tuple[ConstantMotionStage, int] | None:
    """The constant-motion primitive right after a grasp or release (paper: the gripper hides
    the scene then): the first run of frames of segment s in which every demo moves the same
    way (v_min > 0.5 v_std and v_min > 0.03 v_max on the vertical axis), as a mean velocity,
    and the number of frames of segment s it covers (servoing resumes after them)."""
    hz = demos[0].metadata.control_hz
    vz_rows = []
    for d, demo in enumerate(demos):
        part = seg.segments[d][s]
        v = demo.array("ee_velocity")[part.start:part.end, 2]
        vz_rows.append(v)
    length = min(len(v) for v in vz_rows)
    if length < 2:
        return None
    vz = np.stack([v[:length] for v in vz_rows])  # [D, L] camera-frame z (optical axis)
    # Lifting away from the table is -z in the camera frame (z looks down at the scene).
    away = -vz
    v_min, v_std = away.min(axis=0), away.std(axis=0)
    v_max = np.abs(away).max()
    reliable = (v_min > 0.5 * v_std) & (v_min > 0.03 * v_max)
    # Skip the first steps while the gripper is still settling, then take the reliable run.
    start = int(np.argmax(reliable)) if reliable.any() else 0
    if not reliable.any():
        return None
    end = start
    while end < length and reliable[end]:
        end += 1
    if end - start < 2:
        return None
    mean_vz = float(vz[:, start:end].mean())
    # The camera's own twist (x right, y down, z along the optical axis), as the stage
    # machine sends it.
    stage = ConstantMotionStage(name=name, velocity=(0.0, 0.0, mean_vz, 0.0),
                                duration_s=(end - start) / hz)
    return stage, end


def build_plan_from_files(demo_paths: list[Path], cfg: RuntimeConfig,
                          progress: bool = True) -> MotionPlan:
    """Read demos, track, select and assemble, with the runtime config's tracker and planning
    settings (`[tracker]`, `[planning]`)."""
    from tqdm import tqdm

    from robotap.tracking.factory import make_tracker

    demos = [read_demo(p) for p in demo_paths]
    names = [Path(p).stem for p in demo_paths]
    world = None
    if cfg.tracker.backend == "oracle" or cfg.planning.selection == "ground_truth":
        from robotap.drivers.sim.devices import SimWorld

        world = SimWorld.create(cfg.sim)
    tracker = make_tracker(cfg.tracker, world)
    if hasattr(tracker, "register_demo"):
        for demo in demos:
            tracker.register_demo(demo)
    bar = tqdm(total=sum(len(d) for d in demos), desc="tracking demos", unit="frame",
               disable=None if progress else True, mininterval=1.0)

    def report(done: int, total: int, label: str) -> None:
        bar.n = done
        bar.set_postfix_str(label)
        bar.refresh()

    cache = Path(cfg.planning.cache_dir)
    dense = track_demos(demos, tracker, cfg.planning.dense, cache, report)
    segments = plan_segments(demos, names, cfg.planning)

    def selector(tracks: DenseTracks) -> Selector:
        if cfg.planning.selection == "ground_truth":
            from robotap.sim.reference_selection import ground_truth_selector

            return ground_truth_selector(world, demos, tracks, cfg.planning)
        from robotap.planning.selection import paper_selector

        return paper_selector(tracks, demos, cfg.planning)

    select = selector(dense)
    extra = densify_queries(demos, segments, dense, select, cfg.planning)
    if len(extra):
        bar.reset(total=sum(len(d) for d in demos))
        bar.set_description("tracking extra points")
        dense = merge_dense(dense, track_demos(demos, tracker, cfg.planning.dense, cache,
                                               report, queries=extra))
        select = selector(dense)
    bar.close()
    return build_plan(demos, names, dense, tracker, cfg.planning, select, cfg.sim.task,
                      {"gripper_open": cfg.planning.gripper_open}, segments)
