"""The paper's active-point selection for the plan builder: motion clustering of all tracked
points over all demos (`algorithms.clustering`), then per servo segment the first-pass
heuristics and cluster votes of `algorithms.active_points`."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from robotap.algorithms.active_points import ActivePointSelection
from robotap.atomic import atomic_path
from robotap.demo_format import Demo
from robotap.planning.config import PlanningSection, Selector
from robotap.planning.dense_tracking import DenseTracks, default_workers


def cluster_dense(dense: DenseTracks, image_size: tuple[int, int], params: PlanningSection,
                  cache_dir: Path | None = None, clustered_points: int | None = None,
                  progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """labels [N] int (-1 = unassigned) and errors [N] of every tracked point, clustering the
    demos as one long sequence (the paper: "t indexes both time and demos"). Cached.

    clustered_points: cluster only the first this many points (those of an earlier call, whose
    clustering the cache then holds) and assign the others to those clusters' motions
    (`assign_to_clusters`): the plan builder's extra queries do not pay for a second fit, and
    the first points keep their labels. progress: report each clustering phase
    (`robotap.progress`)."""
    from robotap.algorithms.clustering import assign_to_clusters

    if params.compile_cache and (params.compile_cache_dir or cache_dir is not None):
        from robotap.planning.compile_cache import keep_compiled_programs

        keep_compiled_programs(Path(params.compile_cache_dir) if params.compile_cache_dir
                               else cache_dir / "xla")
    tracks = np.concatenate(dense.tracks, axis=1)
    visible = np.concatenate(dense.visible, axis=1) > 0.5
    n = len(tracks) if clustered_points is None else min(int(clustered_points), len(tracks))
    labels, errors, motions = _cluster_cached(tracks[:n], visible[:n], dense, image_size, params,
                                              cache_dir, need_motions=n < len(tracks),
                                              progress=progress)
    if n == len(tracks):
        return labels, errors
    rest = assign_to_clusters(motions, tracks[n:], visible[n:], params.cluster)
    return np.r_[labels, rest.labels], np.r_[errors, rest.errors]


def _cluster_cached(tracks: np.ndarray, visible: np.ndarray, dense: DenseTracks,
                    image_size: tuple[int, int], params: PlanningSection,
                    cache_dir: Path | None, need_motions: bool = True, progress: bool = False):
    from robotap.algorithms.clustering import ClusterMotions
    from robotap.algorithms.clustering.fit import cluster_tracks

    starts = np.cumsum([0] + [t.shape[1] for t in dense.tracks[:-1]])
    schedule = (params.max_clusters, params.cluster, params.seed)
    if params.final_clusters is not None:  # keeps the keys of caches made before K_fin existed
        schedule += (params.final_clusters,)
    key = hashlib.sha256(tracks.tobytes() + visible.tobytes() + repr(
        schedule).encode()).hexdigest()[:24]
    cached = cache_dir / f"clusters_{key}.npz" if cache_dir is not None else None
    if cached is not None and cached.exists():
        with np.load(cached) as z:
            if "cos" in z.files:
                motions = ClusterMotions(z["cos"], z["sin"], z["trans"], z["frame_index"],
                                         int(z["num_frames"]), tuple(int(v) for v in z["image_size"]))
                return z["labels"], z["errors"], motions
            if not need_motions:  # a cache from before the motions were kept
                return z["labels"], z["errors"], None
    from robotap.progress import Progress

    with Progress(0, f"clustering {len(tracks)} points", "phases", enabled=progress) as shown:
        def report(done: int, total: int, note: str) -> None:
            shown.total = total
            shown.update(done, note)

        result = cluster_tracks(tracks, visible, image_size, params.max_clusters, params.cluster,
                                params.seed, episode_starts=starts,
                                final_clusters=params.final_clusters, progress=report,
                                threads=params.workers or default_workers())
    labels, errors, m = np.asarray(result.labels), np.asarray(result.errors), result.motions
    if cached is not None:
        cached.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(cached) as tmp, open(tmp, "wb") as f:
            np.savez(f, labels=labels, errors=errors, cos=m.cos, sin=m.sin, trans=m.trans,
                     frame_index=m.frame_index, num_frames=m.num_frames,
                     image_size=np.asarray(m.image_size))
    return labels, errors, m


def paper_selector(dense: DenseTracks, demos: list[Demo], params: PlanningSection,
                   clustered_points: int | None = None, progress: bool = False) -> Selector:
    """The paper's selection over `dense`; clustered_points, progress: see `cluster_dense`."""
    from robotap.algorithms.active_points import select_active_points
    from robotap.algorithms.plan_thresholds import PRESETS

    h, w = demos[0].frames.shape[1:3]
    labels, errors = cluster_dense(dense, (h, w), params, Path(params.cache_dir),
                                   clustered_points, progress)
    thresholds = params.thresholds if params.thresholds is not None else "auto"
    if isinstance(thresholds, str) and thresholds != "auto":
        thresholds = PRESETS[thresholds]

    def select(tracks: np.ndarray, visible: np.ndarray, s: int) -> np.ndarray:
        # [D, L, N, ...] blocks -> the [D, N, L, ...] layout of select_active_points.
        result = select_active_points(tracks.transpose(0, 2, 1, 3), visible.transpose(0, 2, 1) > 0.5,
                                      labels, errors, thresholds, seed=params.seed + s,
                                      consistent_bank=params.consistent_bank,
                                      rigid_bank_px=params.rigid_bank_px,
                                      bank_from=params.bank_from)
        select.report[s] = selection_note(result)
        return np.asarray(result.indices, dtype=np.int64)

    # What each stage's selection kept and (auto) picked, for the plan's notes.
    select.report = {}
    return select


def selection_note(result: ActivePointSelection) -> str:
    """One line: the points left after each filter, and the thresholds `auto` picked."""
    counts = " ".join(f"{k}={v}" for k, v in result.counts.items())
    picked = ", ".join(f"{p.name}={p.value:.4g}" for p in result.picked)
    return f"{counts}; clusters {result.clusters}" + (f"; auto: {picked}" if picked else "")
