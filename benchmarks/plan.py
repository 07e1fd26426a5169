"""Plan-building steps on generated data: segmentation, clustering (time and ARI), selection.

`robotap-bench plan [--settings K,N,T ...] [--seeds S ...] [--steps-per-phase 100]
    [--restarts 2] [--refine-steps 300] [--track-config configs/sim_pick_place.toml]`
Clustering runs on synthetic rigid scenes (body 0 = static world under a moving camera,
K-1 moving objects, 0.5 px noise, occlusions) with the plan builder's schedule by default
(`--schedule planner`: split to `planning.max_clusters` = 6 whatever K is, delete none, the
planner's refit and restarts): the scores are ARI against the bodies (which counts a body
cut in two against it) and purity (the share of points in a cluster whose majority body is
theirs: what the cluster votes need). `--schedule reference` splits to K + 2 and deletes
back to K (knowing K, which the planner does not).
Tracking: 1000 query points through the 6 demos of the config with its tracker backend, as
the plan builder tracks them (`track_demos` with the phase anchors; no cache).
Segmentation: 6 demos x 300 frames (gripper + force events, alignment of every segment).
Selection: one servo segment of 6 demos x 1000 points x 100 aligned samples, lego_stack
preset and auto.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from robotap.algorithms.active_points import select_active_points
from robotap.algorithms.clustering import ClusterParams, cluster_tracks
from robotap.algorithms.plan_thresholds import PRESETS
from robotap.algorithms.segmentation import (
    DemoSignals,
    align_segment,
    motion_metric,
    segment_demos,
)
from robotap.algorithms.synthetic_scenes import (
    TARGET_BODY,
    adjusted_rand_index,
    make_rigid_scene,
    make_servo_demos,
)
from robotap.planning.config import PlanningSection
from robotap.tracking.protocol import RecordedStateTracker


def _demos(num: int, frames: int, rate: float, seed: int) -> dict[str, DemoSignals]:
    rng = np.random.default_rng(seed)
    demos = {}
    for d in range(num):
        grasp, contact, release = 60 + 3 * d, (140 + 2 * d, 220), 260 - d
        opening = np.full(frames, 0.08)
        opening[grasp:release] = 0.02
        force = rng.normal(0, 0.5, frames)
        force[contact[0] : contact[1]] += 12
        ee = rng.normal(0, 0.02, (frames, 3))
        demos[f"demo_{d}"] = DemoSignals(rate, opening, ee, np.gradient(opening) * rate, force)
    return demos


def bench_segmentation(repeats: int = 5) -> tuple[float, int]:
    demos = _demos(6, 300, 30.0, 0)
    start = time.perf_counter()
    for _ in range(repeats):
        segments = segment_demos(demos, gripper_open=0.04, max_force=8.0)
        for name, segs in segments.items():
            metric = motion_metric(demos[name].ee_velocity, demos[name].finger_velocity)
            for s in segs:
                align_segment(metric, s.start, s.end, 100)
    return (time.perf_counter() - start) / repeats, len(segments["demo_0"])


def bench_selection() -> tuple[float, float, float]:
    demos = make_servo_demos(6, 1000, 100, 0)
    rng = np.random.default_rng(0)
    errors = rng.uniform(5e-5, 2e-4, demos.labels.size)
    start = time.perf_counter()
    preset = select_active_points(demos.tracks, demos.visible, demos.labels, errors,
                                  PRESETS["lego_stack"])
    auto = select_active_points(demos.tracks, demos.visible, demos.labels, errors, "auto")
    elapsed = (time.perf_counter() - start) / 2
    return (elapsed, float(np.mean(demos.labels[preset.indices] == TARGET_BODY)),
            float(np.mean(demos.labels[auto.indices] == TARGET_BODY)))


def bench_tracking(config: str, points: int = 1000, num_demos: int = 6
                   ) -> tuple[float | None, str]:
    """Seconds to track `points` queries through the `num_demos` sim demos of `config` with
    its tracker backend, the way the plan builder does (nothing cached), and what was
    tracked (or why not)."""
    from pathlib import Path

    from robotap.config import RuntimeConfig
    from robotap.config_loader import load_config
    from robotap.demo_format import list_demos, read_demo
    from robotap.planning.build import plan_segments, segment_anchors
    from robotap.planning.dense_tracking import DenseTrackingParams, default_workers, track_demos
    from robotap.tracking.factory import make_tracker

    cfg = load_config(config, RuntimeConfig, [])
    folder = Path(cfg.episodes.demos_dir or f"demos/{cfg.sim.task}")
    paths = list_demos(folder)[:num_demos] if folder.exists() else []
    if len(paths) < num_demos:
        return None, f"{len(paths)} demos in {folder} (need {num_demos}; robotap-record)"
    demos = [read_demo(p) for p in paths]
    world = None
    if cfg.tracker.backend == "oracle":
        from robotap.drivers.sim.devices import SimWorld

        world = SimWorld.create(cfg.sim)
    tracker = make_tracker(cfg.tracker, world)
    if isinstance(tracker, RecordedStateTracker):
        for demo in demos:
            tracker.register_demo(demo)
    # As the plan builder tracks them: `track_demos` with the segments' phase anchors (the
    # classical tracker then tracks each recorded video from each point's start frame).
    segments = plan_segments(demos, [p.stem for p in paths], cfg.planning)
    params = DenseTrackingParams(points=points, query_frames=8)
    start = time.perf_counter()
    workers = cfg.planning.workers or default_workers()
    dense = track_demos(demos, tracker, params, None, anchors=segment_anchors(segments, demos),
                        workers=workers)
    elapsed = time.perf_counter() - start
    frames_total = sum(len(d.frames) for d in demos)
    return elapsed, (f"{cfg.tracker.backend} tracker, {len(dense.queries)} points, {num_demos} "
                     f"demos, {frames_total} frames of "
                     f"{demos[0].frames.shape[2]}x{demos[0].frames.shape[1]}, as the plan builder, "
                     f"{workers} worker(s)")


def purity(truth: np.ndarray, labels: np.ndarray) -> float:
    """Share of points whose cluster's majority body is their own ([N] ints each)."""
    agree = 0
    for c in np.unique(labels):
        agree += np.bincount(truth[labels == c]).max()
    return agree / max(len(labels), 1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="robotap-bench plan", description=__doc__.splitlines()[0])
    parser.add_argument("--settings", nargs="+", default=["3,256,150", "4,512,200", "5,1024,300"],
                        help="clustering problems K,N,T")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--steps-per-phase", type=int, default=100)
    parser.add_argument("--loss-frames", type=int, default=64)
    parser.add_argument("--schedule", choices=["planner", "reference"], default="planner",
                        help="planner: split to planning.max_clusters, delete none; reference: "
                             "split to K + 2, delete to K")
    parser.add_argument("--restarts", type=int, default=2)
    parser.add_argument("--refine-steps", type=int, default=300)
    parser.add_argument("--max-points", type=int, default=0,
                        help="fit the network to this many points, assign the rest (0 = all)")
    parser.add_argument("--track-config", default="configs/sim_pick_place.toml",
                        help="whose demos and tracker backend to time ('' to skip)")
    args = parser.parse_args(argv)

    track_s, tracked = bench_tracking(args.track_config) if args.track_config else (None, "skipped")
    print(f"tracking: {'-' if track_s is None else f'{track_s:.1f} s'} ({tracked})", flush=True)
    segment_s, num_segments = bench_segmentation()
    select_s, preset_share, auto_share = bench_selection()
    params = ClusterParams(steps_per_phase=args.steps_per_phase, loss_frames=args.loss_frames,
                           train_centroids=False, restarts=args.restarts,
                           refine_steps=args.refine_steps, max_points=args.max_points)
    rows = []
    for setting in args.settings:
        k, n, t = (int(v) for v in setting.split(","))
        for seed in args.seeds:
            scene = make_rigid_scene(k, n, t, seed)
            start = time.perf_counter()
            k_max, k_fin = ((PlanningSection().max_clusters, None) if args.schedule == "planner"
                            else (k + 2, k))
            result = cluster_tracks(scene.tracks, scene.visible, scene.image_size, k_max,
                                    params, seed=seed, final_clusters=k_fin)
            elapsed = time.perf_counter() - start
            kept = result.labels >= 0
            ari = adjusted_rand_index(scene.labels[kept], result.labels[kept])
            pure = purity(scene.labels[kept], result.labels[kept])
            rows.append((k, n, t, seed, elapsed, ari, float(kept.mean()), pure))
            print(f"cluster K={k} N={n} T={t} seed={seed} ({k_max} -> {k_fin or k_max}): "
                  f"{elapsed:7.1f} s  ARI {ari:.3f}  purity {pure:.3f}  kept {kept.mean():.2f}",
                  flush=True)

    print()
    print(f"{'step':<34}{'seconds':>10}")
    print(f"{'segmentation + alignment (6x300)':<34}{segment_s:>10.4f}   ({num_segments} segments/demo)")
    print(f"{'selection (6 demos x 1000 pts)':<34}{select_s:>10.4f}   "
          f"(on target: preset {preset_share:.2f}, auto {auto_share:.2f})")
    print(f"\nclustering, {args.schedule} schedule")
    print(f"{'K':>2} {'N':>5} {'T':>4} {'seed':>4} {'seconds':>8} {'ARI':>6} {'purity':>6}")
    for k, n, t, seed, elapsed, ari, _, pure in rows:
        print(f"{k:>2} {n:>5} {t:>4} {seed:>4} {elapsed:>8.1f} {ari:>6.3f} {pure:>6.3f}")
    print(json.dumps({
        "bench": "plan",
        "track_s": None if track_s is None else round(track_s, 2),
        "tracked": tracked,
        "segment_s": round(segment_s, 5),
        "cluster_s": round(float(np.mean([r[4] for r in rows])), 2) if rows else None,
        "select_s": round(select_s, 4),
        "cluster_schedule": args.schedule,
        "cluster_ari_mean": round(float(np.mean([r[5] for r in rows])), 4) if rows else None,
        "cluster_purity_mean": round(float(np.mean([r[7] for r in rows])), 4) if rows else None,
        "cluster_runs": [
            {"K": r[0], "N": r[1], "T": r[2], "seed": r[3], "seconds": round(r[4], 2),
             "ari": round(r[5], 4), "purity": round(r[7], 4)} for r in rows
        ],
        "select_on_target_preset": round(preset_share, 4),
        "select_on_target_auto": round(auto_share, 4),
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
