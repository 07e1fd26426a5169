"""The paper's active-point selection on simulated demos, scored by the sim's ground truth.

`robotap-bench plan_selection [--config configs/sim_pick_place.toml] [--set key=value ...]
    [--presets lego_stack ...]`
Densely tracks the config's demos with its tracker (`[planning.dense]`, cached), clusters all
points over all demos (`[planning.cluster]`, cached), then selects each servo stage's active
points with `auto` thresholds and with the named presets of the paper's table. For each stage
and each threshold set it prints how many points are selected, the fraction of them queried on
the body the stage moves (`reference_selection.stage_bodies`: the object, then its target,
then both once the object rests on the target), the fraction of their tracked positions on
that body at the segment's start, middle and end (`tracked_on_body`: what the tracks follow),
and the thresholds `auto` picked. The plan builder's second round (`densify_queries`) is not
run: these are the selections from the first round's points. The demos must exist (`robotap-record`, see the config).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from robotap.algorithms.active_points import select_active_points
from robotap.algorithms.plan_thresholds import PRESETS
from robotap.config import RuntimeConfig
from robotap.config_loader import load_config
from robotap.demo_format import list_demos, read_demo
from robotap.drivers.sim.devices import SimWorld
from robotap.planning.build import plan_segments, segment_anchors, segment_blocks
from robotap.planning.dense_tracking import track_demos
from robotap.planning.selection import cluster_dense
from robotap.sim.evaluation.reference_selection import (
    query_bodies,
    stage_bodies,
    tracked_on_body,
)
from robotap.tracking.factory import make_tracker
from robotap.tracking.protocol import RecordedStateTracker


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="robotap-bench plan_selection",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/sim_pick_place.toml")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="config overrides, as robotap-runtime --set")
    parser.add_argument("--presets", nargs="*", default=["lego_stack", "apple_on_jello",
                                                         "pass_butter"])
    args = parser.parse_args(argv)
    cfg = load_config(args.config, RuntimeConfig, args.overrides)
    folder = Path(cfg.episodes.demos_dir or f"demos/{cfg.sim.task}")
    paths = list_demos(folder)[: cfg.episodes.demos] if folder.exists() else []
    if not paths:
        raise SystemExit(f"no demos in {folder}: record them with robotap-record --config "
                         f"{args.config} --demos {cfg.episodes.demos} --out {folder}")
    demos = [read_demo(p) for p in paths]
    names = [p.stem for p in paths]
    world = SimWorld.create(cfg.sim)
    tracker = make_tracker(cfg.tracker, world)
    if isinstance(tracker, RecordedStateTracker):
        for demo in demos:
            tracker.register_demo(demo)
    cache = Path(cfg.planning.cache_dir)
    segments = plan_segments(demos, names, cfg.planning)
    start = time.perf_counter()
    # As the plan builder tracks them (phase-aligned starts), so both share the caches.
    dense = track_demos(demos, tracker, cfg.planning.dense, cache,
                        anchors=segment_anchors(segments, demos))
    track_s = time.perf_counter() - start
    frames = sum(len(d.frames) for d in demos)
    h, w = demos[0].frames.shape[1:3]
    start = time.perf_counter()
    labels, errors = cluster_dense(dense, (h, w), cfg.planning, cache)
    cluster_s = time.perf_counter() - start
    bodies = query_bodies(world, demos, dense)
    print(f"{len(demos)} demos, {frames} frames, {len(dense.queries)} points; tracking "
          f"{track_s:.1f} s (0 if cached), clustering {cluster_s:.1f} s (0 if cached); "
          f"cluster sizes {np.bincount(labels[labels >= 0]).tolist()}, "
          f"unassigned {int((labels < 0).sum())}")

    body_names = {int(b): world.physics.model.body(int(b)).name for b in np.unique(bodies)
                  if b >= 0}
    rows = []
    sets = {"auto": "auto", **{name: PRESETS[name] for name in args.presets}}
    for s in range(len(segments.segments)):
        tracks, visible = segment_blocks(segments, dense, s)
        tracks, visible = tracks.transpose(0, 2, 1, 3), visible.transpose(0, 2, 1) > 0.5
        wanted = [world.physics.model.body(name).id for name in stage_bodies(world, s)]
        for set_name, thresholds in sets.items():
            result = select_active_points(tracks, visible, labels, errors, thresholds,
                                          seed=cfg.planning.seed + s,
                                          consistent_bank=cfg.planning.consistent_bank,
                                          rigid_bank_px=cfg.planning.rigid_bank_px,
                                          bank_from=cfg.planning.bank_from)
            on = np.isin(bodies[result.indices], wanted)
            tracked = {}
            for name, frac in (("start", 0.0), ("middle", 0.5), ("end", 1.0)):
                at_frames = [at[int(round(frac * (len(at) - 1)))].round().astype(int)
                             for at in segments.resampled[s]]
                hit, seen = tracked_on_body(world, demos, dense, at_frames, result.indices, wanted)
                tracked[name] = round(hit / seen, 4) if seen else None
            picked = {p.name: round(p.value, 6) for p in result.picked}
            others = np.unique(bodies[result.indices][~on], return_counts=True)
            rows.append({
                "stage": s, "body": "+".join(body_names.get(b, str(b)) for b in wanted),
                "thresholds": set_name,
                "selected": int(result.indices.size),
                "on_object": round(float(on.mean()), 4) if on.size else None,
                "tracked_on_object": tracked,
                "counts": result.counts, "picked": picked,
                "off_object": {body_names.get(int(b), str(b)): int(c)
                               for b, c in zip(*others, strict=True)},
            })
            print(f"stage {s} ({rows[-1]['body']}) {set_name:<16} selected {on.size:4d}  "
                  f"on object {rows[-1]['on_object']}  off: {rows[-1]['off_object']}")
            print(f"    tracked on object (start / middle / end) "
                  f"{' / '.join(str(v) for v in tracked.values())}")
            print(f"    counts {result.counts}")
            if picked:
                print(f"    picked {picked}")
    print(json.dumps({
        "bench": "plan_selection", "config": args.config, "tracker": cfg.tracker.backend,
        "points": int(len(dense.queries)), "frames": int(frames),
        "track_s": round(track_s, 2), "cluster_s": round(cluster_s, 2),
        "stages": rows,
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
