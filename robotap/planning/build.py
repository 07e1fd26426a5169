"""Build a motion plan from demos (paper, "Approach" steps 1-3).

    demos --dense tracking--> tracks of N query points in every demo
          --temporal segmentation (gripper / force events)--> segments shared by all demos
          --alignment (resampling along distance travelled)--> fixed-length blocks
          --active point selection (per servo segment)--> the points each stage servoes on
          --> MotionPlan (servo, gripper, force and constant-motion stages)

The selection step is pluggable (`SelectionMethod`): the paper's heuristics plus clustering
votes (`robotap.algorithms.active_points`, the default), or one the caller passes in (the
simulator's evaluation passes its ground-truth selection, `episodes.selection`, a reference to
measure the paper's against; this package never imports the simulator).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import msgspec
import numpy as np

from robotap.algorithms.segmentation import (
    DemoSignals,
    EventKind,
    Segment,
    SegmentationParams,
    SegmentCountMismatch,
    align_segment,
    constant_motion,
    motion_metric,
    resample,
    segment_demos,
)
from robotap.algorithms.track_cleaning import clean_target_tracks
from robotap.demo_format import Demo, read_demo
from robotap.motion_plan import (
    ConstantMotionStage,
    ForceStage,
    GripperStage,
    MotionPlan,
    ServoStage,
    Stage,
    make_servo_segment,
)
from robotap.planning.config import PlanningSection, Selector
from robotap.planning.dense_tracking import (
    DenseTracks,
    merge_dense,
    track_demos,
)
from robotap.tracking.protocol import (
    RecordedStateTracker,
    Tracker,
    concat_features,
    subset_features,
)

if TYPE_CHECKING:
    from robotap.config import RuntimeConfig


class PlanBuildError(ValueError):
    """The demos cannot make a plan (disagreeing segments, too few active points, ...)."""


def interpolate_tracks(tracks: np.ndarray, visible: np.ndarray, at: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """tracks [N, T, 2], visible [N, T] at fractional frames `at` [L] -> [L, N, 2], [L, N]."""
    i0 = np.floor(at).astype(int)
    i1 = np.minimum(i0 + 1, tracks.shape[1] - 1)
    w = (at - i0)[None, :, None]
    pts = (1 - w) * tracks[:, i0] + w * tracks[:, i1]
    vis = np.minimum(visible[:, i0], visible[:, i1])
    return pts.transpose(1, 0, 2).astype(np.float32), vis.T.astype(np.float32)




@dataclass
class PlanSegments:
    """The temporal decomposition, independent of the tracked points: for each servo (or
    force) segment, the event that starts it, its frames per demo (after any constant-motion
    primitive), their resampling along the distance travelled, and the primitive itself."""

    segments: list[list[Segment]]          # [segment][demo]
    starts: list[EventKind | None]         # [segment]: the event that starts it
    resampled: list[list[np.ndarray]]      # [segment][demo] -> [L] fractional frame indices
    lifts: list[ConstantMotionStage | None]  # [segment]: the primitive that opens it
    force_n: list[float | None]            # [segment]: the demos' median force in contact


def demo_signals(demo: Demo) -> DemoSignals:
    hz = demo.metadata.control_hz
    width = demo.array("gripper_width").astype(np.float64)
    return DemoSignals(rate_hz=hz, gripper_opening=demo.array("gripper_opening").astype(np.float64),
                       ee_velocity=demo.array("ee_velocity")[:, :3],
                       finger_velocity=np.gradient(width) * hz,
                       force_z=demo.array("wrench")[:, 2].astype(np.float64))


def agreeing_demos(demos: list[Demo], names: list[str], params: PlanningSection
                   ) -> tuple[list[Demo], list[str], list[str]]:
    """(demos, names, left out): the demos whose events agree with the majority's. Demos that
    differ are left out while `params.min_demos` remain; otherwise PlanBuildError names them."""
    signals = {n: demo_signals(d) for n, d in zip(names, demos, strict=True)}
    seg_params = SegmentationParams(block_length=params.resample_frames)
    try:
        segment_demos(signals, params.gripper_open, params.max_force, seg_params)
        return demos, names, []
    except SegmentCountMismatch as exc:
        odd = set(exc.names)
        keep = [i for i, n in enumerate(names) if n not in odd]
        if len(keep) < params.min_demos:
            raise PlanBuildError(f"{exc}; leaving them out would leave {len(keep)} demos "
                                 f"(planning.min_demos = {params.min_demos})") from exc
        return [demos[i] for i in keep], [names[i] for i in keep], sorted(odd)


def plan_segments(demos: list[Demo], names: list[str], params: PlanningSection) -> PlanSegments:
    """Segment every demo at its gripper and force events (`algorithms.segmentation`), align
    each segment along the distance travelled, and find the constant-motion primitive after
    each grasp and release."""
    signals = {n: demo_signals(d) for n, d in zip(names, demos, strict=True)}
    seg_params = SegmentationParams(block_length=params.resample_frames)
    try:
        by_demo = segment_demos(signals, params.gripper_open, params.max_force, seg_params)
    except SegmentCountMismatch as exc:
        raise PlanBuildError(str(exc)) from exc
    metrics = {n: motion_metric(sig.ee_velocity, sig.finger_velocity, seg_params)
               for n, sig in signals.items()}
    v_max = max(float(np.linalg.norm(sig.ee_velocity, axis=1).max()) for sig in signals.values())
    out = PlanSegments([], [], [], [], [])
    for s in range(len(by_demo[names[0]])):
        parts = [by_demo[n][s] for n in names]
        after = parts[0].after
        lift = None
        if after in ("grasp", "release"):
            positions = np.stack([align_segment(metrics[n], p.start, p.end, params.resample_frames)
                                  for n, p in zip(names, parts, strict=True)])
            velocity = np.stack([resample(signals[n].ee_velocity, pos)
                                 for n, pos in zip(names, positions, strict=True)])
            motion = constant_motion(velocity, positions, [signals[n].rate_hz for n in names],
                                     v_max, seg_params)
            if motion is not None and motion.end < params.resample_frames - 1:
                # The camera's own twist (x right, y down, z along the optical axis).
                lift = ConstantMotionStage(name=f"move after {after} {s}",
                                           velocity=(*motion.velocity, 0.0),
                                           duration_s=motion.duration)
                parts = [Segment(int(np.ceil(pos[motion.end])), p.end, p.after, p.in_contact)
                         for p, pos in zip(parts, positions, strict=True)]
        force = None
        if parts[0].in_contact:
            force = float(np.median(np.concatenate(
                [signals[n].force_z[p.start:p.end] for n, p in zip(names, parts, strict=True)])))
        out.segments.append(parts)
        out.starts.append(after)
        out.lifts.append(lift)
        out.force_n.append(force)
        out.resampled.append([align_segment(metrics[n], p.start, p.end, params.resample_frames)
                              for n, p in zip(names, parts, strict=True)])
    return out


def segment_anchors(segments: PlanSegments, demos: list[Demo]) -> list[np.ndarray]:
    """Per demo, [K] frame indices of the same events in every demo: first frame, each
    segment's start and end, last frame (dense tracking aligns the demos' phases with them)."""
    out = []
    for d, demo in enumerate(demos):
        marks = [0] + [x for seg in segments.segments for x in (seg[d].start, seg[d].end)]
        marks.append(len(demo.frames) - 1)
        out.append(np.maximum.accumulate(np.clip(marks, 0, len(demo.frames) - 1)))
    return out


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
    for s in range(len(segments.segments)):
        tracks, visible = segment_blocks(segments, dense, s)
        chosen = np.asarray(select(tracks, visible, s), dtype=np.int64)
        if chosen.size < 3:
            continue
        for d, part in enumerate(segments.segments[s]):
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
               segments: PlanSegments | None = None,
               selection_name: str = "paper") -> MotionPlan:
    """Stages in order: for each segment, the gripper action of the event that starts it,
    its constant-motion primitive, then a servo stage (a force stage inside a contact)."""
    segments = segments or plan_segments(demos, names, params)
    h, w = demos[0].frames.shape[1:3]
    stages: list[Stage] = []
    cleaning: dict[str, str] = {}
    n_segments = len(segments.segments)
    for s in range(n_segments):
        after = segments.starts[s]
        if after in ("grasp", "release"):
            # Close fully (the fingers stop on the object); open as wide as the demos did.
            action = "close" if after == "grasp" else "open"
            target = 0.0 if action == "close" else max(
                float(demo.array("gripper_width").max()) for demo in demos)
            stages.append(GripperStage(name=f"{action} gripper {s}", action=action,
                                       target_width_m=target))
        if segments.lifts[s] is not None:
            stages.append(segments.lifts[s])
        tracks, visible = segment_blocks(segments, dense, s)
        chosen = np.asarray(select(tracks, visible, s), dtype=np.int64)
        stage_name = _stage_name(s, segments, n_segments)
        if chosen.size < params.min_points:
            if s == n_segments - 1:
                # The retreat after the last release often has nothing to servo on: the plan
                # ends with the release (and its primitive).
                break
            raise PlanBuildError(f"servo stage {s} ({stage_name}): only {chosen.size} active "
                                 f"points (need {params.min_points})")
        if chosen.size > params.max_points:
            chosen = _spread_sample(chosen, dense.queries, params.max_points, params.seed + s)
        stage_visible = visible[:, :, chosen]
        if params.clean_tracks:
            stage_visible, dropped = clean_target_tracks(tracks[:, :, chosen], stage_visible)
            cleaning[stage_name] = (f"{dropped} of {int((visible[:, :, chosen] >= 0.5).sum())} "
                                    "visible positions dropped as inconsistent")
        dense_features = subset_features(dense.features, chosen)
        stage_tracks = [t[chosen] for t in dense.tracks]
        if params.stage_queries == "segment_start":
            features = segment_query_features(
                demos, tracker, stage_tracks, stage_visible, segments.resampled[s],
                params.stage_query_window, dense_features)
        else:
            features = dense_features
        final_features = None
        if params.final_queries == "segment_end":
            final_features = segment_query_features(
                demos, tracker, stage_tracks, stage_visible, segments.resampled[s],
                params.stage_query_window, dense_features, at="end")
        segment = make_servo_segment(
            features, tracks[:, :, chosen], stage_visible,
            (h, w), point_ids=chosen.astype(np.int32), demo_names=names,
            end_frames=[int(round(at[-1])) for at in segments.resampled[s]],
            final_features=final_features)
        force = segments.force_n[s]
        if force is not None:
            target = params.force_target_n if params.force_target == "paper" else max(force, 0.0)
            stages.append(ForceStage(name=stage_name, segment=segment, target_force_n=target))
        else:
            stages.append(ServoStage(name=stage_name, segment=segment))
    return MotionPlan(task_name=task_name, task_config=task_config or {},
                      tracker_backend=tracker.name, tracker_fingerprint=tracker.fingerprint(),
                      stages=stages, demo_names=names,
                      notes={"selection": selection_name,
                             "points_tracked": str(dense.features.count),
                             **{f"selection stage {s}": note
                                for s, note in getattr(select, "report", {}).items()}})


def segment_query_features(demos: list[Demo], tracker: Tracker, tracks: list[np.ndarray],
                           visible: np.ndarray, resampled: list[np.ndarray], window: float,
                           fallback, at: Literal["start", "end"] = "start") -> object:
    """Query features of a stage's points taken at the start (or the end) of its segment.

    tracks: per demo, [N, T_d, 2] the points' dense tracks; visible [D, L, N]: their (cleaned)
    visibility in the segment's resampled frames; resampled: per demo, [L] fractional frame
    indices. Each point is queried in the earliest resampled frame (within the first `window`
    of the segment, any demo) where it is visible, at its tracked position in that demo frame
    (at = "end": the latest, within the last `window`); a point visible in none of them keeps
    its `fallback` (dense query) features. Returns QueryFeatures in the points' order.
    """
    if at == "end":  # the same choice over the frames in reverse order
        visible = visible[:, ::-1]
        resampled = [r[::-1] for r in resampled]
    d_count, length, n = visible.shape
    first = max(1, int(np.ceil(window * length)))
    seen = visible[:, :first] >= 0.5  # [D, L', N]
    # A point tracked as visible right at the border can sit a fraction of a pixel outside
    # the image (tracker noise): that position is no place to query it from.
    h, w = demos[0].frames.shape[1:3]
    for d in range(d_count):
        at = tracks[d][:, np.round(resampled[d][:first]).astype(int)]  # [N, L', 2]
        inside = ((at[..., 0] >= 0) & (at[..., 0] < w) & (at[..., 1] >= 0) & (at[..., 1] < h))
        seen[d] &= inside.T
    # Earliest frame over demos, ties to the most confident demo.
    score = np.where(seen, 2.0 - np.arange(first)[None, :, None] / first + visible[:, :first], -1)
    flat = score.reshape(d_count * first, n)
    best = flat.argmax(axis=0)
    has = flat.max(axis=0) > 0
    d_of, l_of = np.divmod(best, first)
    parts, order = [], []
    for d in np.unique(d_of[has]):
        idx = np.flatnonzero(has & (d_of == d))
        frame = np.round(resampled[d][l_of[idx]]).astype(int)
        xy = tracks[d][idx, frame]
        queries = np.stack([frame, xy[:, 1], xy[:, 0]], axis=1).astype(np.float32)
        parts.append(tracker.query_features(demos[d].frames, queries))
        order.append(idx)
    missing = np.flatnonzero(~has)
    if missing.size:
        parts.append(subset_features(fallback, missing))
        order.append(missing)
    joined = concat_features(parts)
    return subset_features(joined, np.argsort(np.concatenate(order)))


def _spread_sample(chosen: np.ndarray, queries: np.ndarray, k: int, seed: int) -> np.ndarray:
    """k of `chosen`, reproducibly, spread over the query frames: a plain random draw keeps
    few of the rare far-away points, and those are what the start of a reach servoes on."""
    rng = np.random.default_rng(seed)
    order = chosen[np.lexsort((rng.random(chosen.size), queries[chosen, 1], queries[chosen, 0]))]
    take = np.linspace(0, order.size - 1, k).round().astype(int)
    return np.sort(order[np.unique(take)])


def _stage_name(s: int, segments: PlanSegments, n: int) -> str:
    """reach / carry / press / finish, by what ends and what starts the segment."""
    if segments.force_n[s] is not None:
        return f"press {s}"
    ends_with = segments.starts[s + 1] if s + 1 < n else None
    if ends_with == "grasp":
        return f"reach {s}"
    if ends_with == "release":
        return f"place {s}"
    if ends_with == "contact_start":
        return f"approach {s}"
    return f"finish {s}"


# Makes a stage selector from the demos and their dense tracks.
SelectorFactory = Callable[[list[Demo], DenseTracks], Selector]


@dataclass(frozen=True)
class SelectionMethod:
    """Which selection picks each stage's active points, and what a plan records of it.

    name: recorded in the plan (its settings and notes).
    make: the selector factory; None = the paper's selection
        (`robotap.planning.selection.paper_selector`).
    settings: the method's own settings, recorded with the `[planning]` ones so that a plan
        made with others is known to be stale.
    """

    name: str = "paper"
    make: SelectorFactory | None = None
    settings: Mapping[str, object] = field(default_factory=dict)


PAPER_SELECTION = SelectionMethod()


def build_plan_from_files(demo_paths: list[Path], cfg: RuntimeConfig, tracker: Tracker,
                          selection: SelectionMethod = PAPER_SELECTION,
                          progress: bool = True,
                          timings: dict[str, float] | None = None) -> MotionPlan:
    """Read demos, track them with `tracker`, select and assemble, with the runtime config's
    planning settings (`[planning]`). `timings`, if given, receives the wall seconds of each
    phase: "tracking", "clustering and selection", "extra tracking", "stages" (the second
    selection and the stages' assembly)."""
    from robotap.progress import Progress

    last = time.perf_counter()

    def lap(phase: str) -> None:
        nonlocal last
        now = time.perf_counter()
        if timings is not None:
            timings[phase] = now - last
        last = now

    demos = [read_demo(p) for p in demo_paths]
    names = [Path(p).stem for p in demo_paths]
    if isinstance(tracker, RecordedStateTracker):
        for demo in demos:
            tracker.register_demo(demo)
    bar = Progress(sum(len(d) for d in demos), "tracking demos", "frames", enabled=progress)

    def report(done: int, total: int, label: str) -> None:
        bar.update(done, label)

    cache = Path(cfg.planning.cache_dir)
    demos, names, left_out = agreeing_demos(demos, names, cfg.planning)
    if left_out:
        print(f"left out of the plan: {', '.join(left_out)} (their grasp, release or contact "
              f"events differ from the other {len(names)} demos'; retake them)", flush=True)
    segments = plan_segments(demos, names, cfg.planning)
    anchors = segment_anchors(segments, demos)
    workers = cfg.planning.workers
    dense = track_demos(demos, tracker, cfg.planning.dense, cache, report, anchors=anchors,
                        workers=workers)
    lap("tracking")

    def selector(tracks: DenseTracks) -> Selector:
        if selection.make is not None:
            return selection.make(demos, tracks)
        from robotap.planning.selection import paper_selector

        # The extra queries join the first clustering's clusters rather than refit it.
        return paper_selector(tracks, demos, cfg.planning, clustered_points, progress)

    clustered_points = len(dense.queries)

    bar.close()
    select = selector(dense)
    extra = densify_queries(demos, segments, dense, select, cfg.planning)
    lap("clustering and selection")
    if len(extra):
        bar = Progress(sum(len(d) for d in demos), f"tracking {len(extra)} extra points",
                       "frames", enabled=progress)
        dense = merge_dense(dense, track_demos(demos, tracker, cfg.planning.dense, cache,
                                               report, queries=extra, anchors=anchors,
                                               workers=workers))
        bar.close()
        lap("extra tracking")
        select = selector(dense)
    plan = build_plan(demos, names, dense, tracker, cfg.planning, select, cfg.sim.task,
                      {"gripper_open": cfg.planning.gripper_open,
                       "planning": planning_settings(cfg.planning, selection)}, segments,
                      selection.name)
    lap("stages")
    if left_out:
        plan = msgspec.structs.replace(plan, notes={
            **plan.notes, "left out": ", ".join(left_out) + " (events differ from the others')"})
    return plan


# Where the selection's entries sit in a plan's recorded settings: after the `[planning]`
# keys they followed when they were `[planning]` settings, so that plans made then keep their
# digests (and are not rebuilt). A method's other settings go last.
_SELECTION_KEYS_AFTER = {"selection": "resample_frames", "gt_min_visibility": "densify_below"}


def planning_settings(params: PlanningSection,
                      selection: SelectionMethod = PAPER_SELECTION) -> dict:
    """The `[planning]` settings and the selection method's that shape a plan, as plain
    values (a plan keeps them in `task_config["planning"]`; the sim runtime rebuilds a plan
    made with others)."""
    settings = msgspec.to_builtins(params)
    # Where the caches live, how many processes track and whether compiled programs are
    # kept do not change the plan.
    settings.pop("cache_dir", None)
    # How many demos must agree changes a plan only through the demos it uses, and those
    # are in the plan (`demo_names`); a plan made before the setting keeps its digest.
    settings.pop("min_demos", None)
    settings.pop("workers", None)
    settings.pop("compile_cache", None)
    settings.pop("compile_cache_dir", None)
    # A setting added later, at its default, is left out: plans made before it existed (with
    # that same behaviour) are not rebuilt and keep their digests.
    if settings.get("final_clusters") is None:
        settings.pop("final_clusters", None)
    if settings.get("rigid_bank_px") == 0.0:
        settings.pop("rigid_bank_px", None)
    if settings.get("bank_from") == "clusters":
        settings.pop("bank_from", None)
    if settings.get("final_queries") == "none":
        settings.pop("final_queries", None)
    if settings["dense"].get("mode") == "online":
        settings["dense"].pop("mode")
    own = {"selection": selection.name, **selection.settings}
    follows = {after: moved for moved, after in _SELECTION_KEYS_AFTER.items()}
    placed: dict = {}
    for key, value in settings.items():
        placed[key] = value
        if follows.get(key) in own:
            placed[follows[key]] = own.pop(follows[key])
    return {**placed, **own}
