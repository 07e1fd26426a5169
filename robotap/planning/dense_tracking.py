"""Dense demo tracking (paper, "Approach" step 1): sample many query points across the demos'
frames, compute their query features once, and track all of them through every demo with
the configured backend (cross-video queries, as TAPIR does). Results are cached per demo,
backend fingerprint and query set, so a rebuilt plan does not re-track.
"""

from __future__ import annotations

import hashlib
import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, NamedTuple

import msgspec
import numpy as np

from robotap.atomic import atomic_path
from robotap.demo_format import Demo
from robotap.tracking.protocol import (
    BoundedTracker,
    OfflineFeatureTracker,
    QueryFeatures,
    Tracker,
    VideoTracker,
    concat_features,
    subset_features,
)


class DenseTrackingParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """points: query points in total, spread evenly over the demos and, within a demo, over
    `query_frames` evenly spaced frames (the paper: "randomly select many points").
    margin_px: keep queries this far from the image border. seed: sampling seed.
    mode: how a tracker without `track_video` (TAPIR) goes through a demo: "online", frame
    by frame from the first frame with the causal state (what the live robot runs), or
    "offline", the whole demo at once with the offline model (`OfflineFeatureTracker`:
    every point tracked forwards and backwards from every frame; TAPIR only)."""

    points: Annotated[int, msgspec.Meta(ge=16, le=20000)] = 1024
    query_frames: Annotated[int, msgspec.Meta(ge=1, le=64)] = 4
    margin_px: Annotated[int, msgspec.Meta(ge=0)] = 8
    seed: int = 0
    # Added after plans recorded these settings: the build leaves it out at "online", so
    # older plans keep their digests (`planning.build.planning_settings`).
    mode: Literal["online", "offline"] = "online"


@dataclass
class DenseTracks:
    """queries: [N, 4] (demo, t, y, x) of every query point; features: their query features;
    tracks[d]: [N, T_d, 2] float32 (x, y) px in demo d; visible[d]: [N, T_d] float32 in [0, 1]."""

    queries: np.ndarray
    features: QueryFeatures
    tracks: list[np.ndarray]
    visible: list[np.ndarray]


def sample_queries(demos: list[Demo], params: DenseTrackingParams) -> np.ndarray:
    """[N, 4] float (demo index, frame t, y, x), N = params.points (split over demos)."""
    rng = np.random.default_rng(params.seed)
    per_demo = np.full(len(demos), params.points // len(demos))
    per_demo[: params.points % len(demos)] += 1
    rows = []
    for d, (demo, n) in enumerate(zip(demos, per_demo, strict=True)):
        t_count, h, w = demo.frames.shape[:3]
        frames = np.unique(np.linspace(0, t_count - 1, params.query_frames).round().astype(int))
        t = rng.choice(frames, size=n)
        m = params.margin_px
        y = rng.uniform(m, h - 1 - m, size=n)
        x = rng.uniform(m, w - 1 - m, size=n)
        rows.append(np.stack([np.full(n, d), t, y, x], axis=1))
    return np.concatenate(rows).astype(np.float64)


def _cache_key(demo: Demo, fingerprint: str, queries: np.ndarray,
               starts: np.ndarray | None = None, own: np.ndarray | None = None) -> str:
    """own: [N] bool, given for offline tracking (which points the constraint holds to, so
    that two demos with the same frames, each the other's copy, do not share an entry).
    Keys without it are those of before offline tracking existed (their caches hold)."""
    h = hashlib.sha256()
    h.update(fingerprint.encode())
    h.update(np.ascontiguousarray(queries).tobytes())
    if own is not None:
        h.update(b"offline")
        h.update(np.ascontiguousarray(own, bool).tobytes())
    if starts is not None:
        h.update(b"video")
        h.update(np.ascontiguousarray(starts).tobytes())
    h.update(np.ascontiguousarray(demo.frames[:: max(1, len(demo.frames) // 8)]).tobytes())
    h.update(str(demo.frames.shape).encode())
    return h.hexdigest()[:24]


def _video_key(demo: Demo, fingerprint: str) -> str:
    """A demo's video under one tracker's settings (its keypoint file's name). Every frame
    counts (a grid of every 8th pixel of each): keypoints of another video would give wrong
    tracks silently."""
    h = hashlib.sha256(b"keypoints")
    h.update(fingerprint.encode())
    h.update(np.ascontiguousarray(demo.frames[:, ::8, ::8]).tobytes())
    h.update(str(demo.frames.shape).encode())
    return h.hexdigest()[:24]


def _save_npz_atomic(path: Path, **arrays: np.ndarray) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)


def align_frames(t: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Frames `t` [N] of one demo mapped to another, piecewise linearly between matching
    anchors (`src`, `dst` [K] increasing frame indices of the same events in the two demos:
    start, grasp, release, ..., end). Returns [N] int frame indices of the other demo."""
    return np.round(np.interp(np.asarray(t, float), src, dst)).astype(np.int64)


def start_frames(queries: np.ndarray, anchors: list[np.ndarray], d: int) -> np.ndarray:
    """[N] the frame of demo d at the same phase of the task as each query's own frame."""
    out = np.zeros(len(queries), np.int64)
    for q in np.unique(queries[:, 0]).astype(int):
        sel = queries[:, 0] == q
        out[sel] = align_frames(queries[sel, 1], anchors[q], anchors[d])
    return out


def track_demos(demos: list[Demo], tracker: Tracker, params: DenseTrackingParams,
                cache_dir: Path | None = None,
                progress: Callable[[int, int, str], None] | None = None,
                queries: np.ndarray | None = None,
                anchors: list[np.ndarray] | None = None, workers: int = 1) -> DenseTracks:
    """Track `params.points` queries, sampled over all demos (or the given `queries` [N, 4]
    (demo, t, y, x)), through every demo.

    anchors: per demo, [K] frame indices of the same K events (segment boundaries), for
    trackers that track a recorded video from a start frame per point (`track_video`, the
    classical tracker): each point starts in each demo where that demo is at the phase of the
    point's query frame. None: the demos' time fractions. Trackers without `track_video`
    (TAPIR, the oracle) run online through each demo from its first frame, or, with
    params.mode = "offline", through the whole demo at once (`track_features_offline`; the
    points queried in that demo forced through their query, the others found from their
    features on every frame, so no start frame applies).
    progress(done_frames, total_frames, label) is called as tracking goes.
    workers: demos tracked at once by a `track_video` tracker, each in its own process; 0 =
    one per CPU this process may use (the tracks do not depend on it).
    """
    offline = params.mode == "offline"
    if offline and not isinstance(tracker, OfflineFeatureTracker):
        raise ValueError(
            f"planning.dense.mode = 'offline': the {tracker.name!r} tracker has no offline "
            "model to track query features through a whole demo (only TAPIR has); use "
            "planning.dense.mode = 'online'")
    queries = sample_queries(demos, params) if queries is None else np.asarray(queries, float)
    parts, order = [], []
    for d, demo in enumerate(demos):
        sel = np.flatnonzero(queries[:, 0] == d)
        if sel.size:
            parts.append(tracker.query_features(demo.frames, queries[sel][:, 1:4]))
            order.append(sel)
    # Features are made demo by demo; keep them in the order of `queries`.
    queries = queries[np.concatenate(order)]
    features = concat_features(parts)
    total = sum(len(demo.frames) for demo in demos)
    done = 0
    tracks: list[np.ndarray | None] = [None] * len(demos)
    visible: list[np.ndarray | None] = [None] * len(demos)
    by_video = isinstance(tracker, VideoTracker) and not offline
    if by_video and anchors is None:
        anchors = [np.array([0, len(demo.frames) - 1]) for demo in demos]
    todo: dict[int, tuple[Path | None, _VideoJob]] = {}  # demo -> (its cache file, its job)
    fingerprint = tracker.fingerprint()
    for d, demo in enumerate(demos):
        starts = start_frames(queries, anchors, d) if by_video else None
        own = queries[:, 0] == d if offline else None
        key = _cache_key(demo, fingerprint, queries, starts, own)
        cached = cache_dir / f"{key}.npz" if cache_dir is not None else None
        if cached is not None and cached.exists():
            with np.load(cached) as z:
                tracks[d], visible[d] = z["tracks"], z["visible"]
            done += len(demo.frames)
            if progress:
                progress(done, total, f"demo {d} (cached)")
            continue
        if by_video:
            # Own-demo points start exactly at their query; the others are searched for.
            own = (queries[:, 0] == d) & (starts == np.round(queries[:, 1]))
            # What the tracker detects in this demo is kept for its next tracking here (the
            # plan builder's extra points come through the same frames).
            keep = (cache_dir / "keypoints" / f"{_video_key(demo, fingerprint)}.npz"
                    if cache_dir is not None else None)
            todo[d] = (cached, _VideoJob((demo.frames, features, starts, own), keep))
            continue
        if offline:
            tracks[d], visible[d] = tracker.track_features_offline(
                demo.frames, features, queries[:, 1:4], own)
            if progress:
                progress(done + len(demo.frames), total, f"demo {d} (offline)")
        else:
            tracks[d], visible[d] = _track_online(tracker, features, demo, d, progress, done,
                                                  total)
        done += len(demo.frames)
        if cached is not None:
            _save_npz_atomic(cached, tracks=tracks[d], visible=visible[d])
    for d, (pts, vis) in _track_videos(tracker, {d: job for d, (_, job) in todo.items()},
                                       workers or default_workers()):
        tracks[d], visible[d] = pts, vis
        done += len(demos[d].frames)
        if progress:
            progress(done, total, f"demo {d}")
        cached = todo[d][0]
        if cached is not None:
            _save_npz_atomic(cached, tracks=pts, visible=vis)
    return DenseTracks(queries, features, tracks, visible)  # type: ignore[arg-type]


def default_workers() -> int:
    """The CPUs this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


class _VideoJob(NamedTuple):
    """One demo's `track_video` call: its positional arguments (frames first) and the file
    that keeps its keypoints (None: none kept)."""

    args: tuple
    keypoints: Path | None


def _track_videos(tracker: VideoTracker, jobs: dict[int, _VideoJob], workers: int):
    """(demo, (points, visibility)) of every job, as each finishes: in this process with one
    worker, else over `workers` processes (each demo's video tracking is independent of the
    others and of where it runs: the same arrays either way)."""
    if workers <= 1 or len(jobs) <= 1:
        for d, job in jobs.items():
            yield d, tracker.track_video(*job.args, keypoints=job.keypoints)
        return
    # Spawned, not forked: the parent may already run JAX's threads, which a fork would copy
    # in whatever state they are.
    with ProcessPoolExecutor(min(workers, len(jobs)), initializer=_prepare_worker,
                             initargs=(tracker,),
                             mp_context=multiprocessing.get_context("spawn")) as pool:
        # The bound method travels with its tracker (which pickles as its config). Longest
        # video first: the last one to finish is then a short one.
        order = sorted(jobs, key=lambda d: -len(jobs[d].args[0]))
        futures = {pool.submit(tracker.track_video, *jobs[d].args, keypoints=jobs[d].keypoints): d
                   for d in order}
        for future in as_completed(futures):
            yield futures[future], future.result()


def _prepare_worker(tracker: VideoTracker) -> None:
    """A tracking worker's set-up: the tracker's own `prepare_worker_process()` if it has
    one (the classical tracker's sets OpenCV's thread pool to one thread: the workers
    already take one CPU each)."""
    prepare = getattr(tracker, "prepare_worker_process", None)
    if callable(prepare):
        prepare()


def _track_online(tracker: Tracker, features: QueryFeatures, demo: Demo, d: int,
                  progress: Callable[[int, int, str], None] | None, done: int, total: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The demo tracked online from its first frame (trackers without `track_video`)."""
    pts = np.zeros((features.count, len(demo.frames), 2), np.float32)
    vis = np.zeros((features.count, len(demo.frames)), np.float32)
    # A tracker with a bounded query set (TAPIR's largest bucket) takes the points in
    # chunks, each through the whole demo with its own online state.
    chunk = (tracker.max_queries if isinstance(tracker, BoundedTracker) else 0) or features.count
    chunks = range(0, features.count, chunk)
    for c, lo in enumerate(chunks):
        idx = np.arange(lo, min(lo + chunk, features.count))
        tracker.set_queries(features if len(chunks) == 1 else subset_features(features, idx))
        for t, frame in enumerate(demo.frames):
            p, v = tracker.step(frame)
            pts[idx, t], vis[idx, t] = p, v
            if c == len(chunks) - 1:
                done += 1
            if progress and (t % 10 == 0 or t == len(demo.frames) - 1):
                progress(done, total, f"demo {d}, points {lo}-{idx[-1]}")
    return pts, vis


def merge_dense(a: DenseTracks, b: DenseTracks) -> DenseTracks:
    """The points of `a` followed by those of `b` (same demos, same tracker)."""
    return DenseTracks(np.concatenate([a.queries, b.queries]),
                       concat_features([a.features, b.features]),
                       [np.concatenate([x, y]) for x, y in zip(a.tracks, b.tracks, strict=True)],
                       [np.concatenate([x, y]) for x, y in zip(a.visible, b.visible, strict=True)])
