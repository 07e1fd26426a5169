"""The whole plan build, timed by phase: what a user waits for after teaching.

`robotap-bench plan_build [--config configs/sim_pick_place.toml] [--set key=value ...]
[--cache cold|warm] [--repeat N]` builds the config's plan from its demos (recorded with the
scripted demonstrator first if missing, as `robotap-runtime` does) exactly as `robotap-plan
build` does, and prints the wall time of each phase (`build_plan_from_files(timings=...)`):
the dense tracking of the demos, the clustering and selection, the tracking of the extra
points near the selected ones, and the stages (the second selection and their assembly),
with the plan's digest (the same digest from two commits means they built the same plan).

--cache cold (the default) gives each build an empty `planning.cache_dir`: nothing tracked,
no compiled clustering program (a first build). warm keeps one cache directory for all the
repeats, so repeats after the first show a rebuild (nothing re-tracked, the clustering
compiled once).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

PHASES = ("tracking", "clustering and selection", "extra tracking", "stages")


def build_once(config: str, overrides: list[str], cache_dir: Path) -> tuple[dict, str, dict]:
    """(phase seconds, plan digest, what was built) of one build with `cache_dir`."""
    from robotap.config import RuntimeConfig
    from robotap.config_loader import load_config
    from robotap.motion_plan import plan_digest
    from robotap.sim.evaluation.episodes import ensure_demos
    from robotap.sim.evaluation.plan_inputs import build_plan_for

    cfg = load_config(config, RuntimeConfig, [*overrides,
                                              f'planning.cache_dir="{cache_dir}"'])
    demos = ensure_demos(cfg)
    timings: dict[str, float] = {}
    start = time.perf_counter()
    plan = build_plan_for(demos, cfg, progress=False, timings=timings)
    timings["total"] = time.perf_counter() - start
    what = {"task": cfg.sim.task, "tracker": cfg.tracker.backend, "demos": len(demos),
            "points": cfg.planning.dense.points, "workers": cfg.planning.workers,
            "stages": len(plan.stages),
            "frame": f"{cfg.sim.camera_width}x{cfg.sim.camera_height}"}
    return timings, plan_digest(plan), what


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="robotap-bench plan_build",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/sim_pick_place.toml")
    parser.add_argument("--set", action="append", default=[], dest="overrides",
                        metavar="KEY=VALUE", help="config override, as robotap-plan build takes")
    parser.add_argument("--cache", choices=["cold", "warm"], default="cold")
    parser.add_argument("--repeat", type=int, default=1)
    args = parser.parse_args(argv)
    if args.repeat < 1:
        parser.error(f"--repeat {args.repeat}: must be at least 1")

    runs: list[dict] = []
    digests: list[str] = []
    what: dict = {}
    with tempfile.TemporaryDirectory(prefix="robotap-plan-build-") as scratch:
        for r in range(args.repeat):
            cache = Path(scratch) / (f"cold_{r}" if args.cache == "cold" else "warm")
            timings, digest, what = build_once(args.config, args.overrides, cache)
            runs.append(timings)
            digests.append(digest)

    print(f"plan build: {what['task']}, {what['tracker']} tracker, {what['demos']} demos at "
          f"{what['frame']}, {what['points']} points, {what['stages']} stages, "
          f"cache {args.cache}, {args.repeat} build(s)")
    header = f"{'phase':<26}" + "".join(f"{'build ' + str(r + 1):>10}" for r in range(len(runs)))
    print(header)
    for phase in (*PHASES, "total"):
        print(f"{phase:<26}" + "".join(f"{run.get(phase, 0.0):>9.1f}s" for run in runs))
    print("plan digest:", ", ".join(sorted(set(d[:12] for d in digests))))
    median = {phase.replace(" ", "_") + "_s": round(statistics.median(
        run.get(phase, 0.0) for run in runs), 2) for phase in (*PHASES, "total")}
    # Warm: the first build fills the cache, the later ones are rebuilds; their median is
    # what a rebuild costs, the first one's total what a first build does.
    extra = ({"first_total_s": round(runs[0]["total"], 2),
              "rebuild_total_s": round(statistics.median(r["total"] for r in runs[1:]), 2)}
             if args.cache == "warm" and len(runs) > 1 else {})
    print(json.dumps({"bench": "plan_build", **what, "cache": args.cache, "builds": len(runs),
                      **median, **extra,
                      "total_s_each": [round(r["total"], 2) for r in runs],
                      "plan_digest": digests[-1],
                      "same_plan_every_build": len(set(digests)) == 1}))
    return 0
