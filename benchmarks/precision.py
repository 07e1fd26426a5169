"""The paper's precision experiment ("Real world precision", appendix table `precision_table`)
in simulation: placement error of `pick_place` at three new pad placements.

    robotap-bench precision [--runs R] [--tracker oracle|classical|tapir] [--out results.json]
                            [--png placements.png] [--conditions near,far,rotated] [--record]
                            [--from-results results.json]

6 demos from 3 pad/cube configurations (2 each; `robotap/sim/evaluation/precision.py`), recorded by the
scripted demonstrator into `demos/precision_pick_place/` (once), one plan built from them
(`cache/precision/`), then R runs at each of Near (the pad between the demos' pads), Far (the
opposite side of the workspace, the cube on the other side of the pad) and Rotated (the pad
yawed 90 degrees at an unseen location); the cube's start varies per run (+-2 cm, +-45 deg).
Every run is the full runtime (`robotap.sim.evaluation.episodes.run_one_episode`: every actor over a zenoh
session, configs/sim_pick_place.toml). The error is the cube centre minus the pad centre in
the pad's frame, mm, over the runs that left the cube resting on the pad. bias = |mean (x, y)|,
spread = sqrt((std_x^2 + std_y^2) / 2). The table sits next to the paper's (a real gear on
graph paper, TAPIR); the scatter plot (like the paper's Fig. 6) goes to `--png`, per-run
results to `--out` (JSON, written atomically after every condition); the last line printed is
one JSON object of headline figures.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time
from pathlib import Path

import robotap.sim  # noqa: F401  (headless GL before mujoco)

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "sim_pick_place.toml"
FIRST_SEED = {"near": 1000, "far": 2000, "rotated": 3000}


def load_cfg(args: argparse.Namespace):
    from robotap.config import RuntimeConfig
    from robotap.config_loader import load_config

    overrides = [
        f'tracker.backend="{args.tracker}"',
        f'episodes.demos_dir="{args.demos_dir}"',
        f'plan.path="{args.plan}"' if args.plan else
        f'plan.path="cache/precision/pick_place_{args.tracker}.plan"',
        f'runtime.runs_dir="{args.runs_dir}"',
        *args.overrides,
    ]
    return load_config(CONFIG, RuntimeConfig, overrides)


def demo_offsets(demo_paths: list[Path], physics) -> list[tuple[float, float]]:
    """Where each demo left the cube relative to the pad (pad frame, mm), from its last
    recorded simulator state."""
    from robotap.demo_format import read_demo
    from robotap.sim.tasks.pick_place import offset_in_pad_frame_mm

    out = []
    for p in demo_paths:
        qpos = read_demo(p).array("sim_qpos")[-1]
        d = physics.scratch_data(qpos)
        r = d.body("pad").xmat.reshape(3, 3)
        out.append(offset_in_pad_frame_mm(d.body("cube").xpos, d.body("pad").xpos,
                                          math.atan2(r[1, 0], r[0, 0])))
    return out


def _demo_matches(path: Path, k: int, physics) -> bool:
    """A cached demo is reused only if its pad stands where demo k's configuration puts it."""
    from robotap.demo_format import DemoFormatError, read_demo
    from robotap.sim.evaluation.precision import demo_placement
    from robotap.sim.tasks.base import wrap_angle

    try:
        demo = read_demo(path)
        qpos = demo.array("sim_qpos")[0]
        ee_quat = demo.array("ee_pose")[-1][3:]
    except (DemoFormatError, KeyError, OSError):
        return False
    d = physics.scratch_data(qpos)
    r = d.body("pad").xmat.reshape(3, 3)
    pl = demo_placement(k)
    if not (math.dist(d.body("pad").xpos[:2], pl.pad_xy) < 1e-3
            and abs(math.atan2(r[1, 0], r[0, 0]) - pl.pad_yaw) < 1e-3):
        return False
    if pl.place_tcp_yaw is None:
        return True
    # R_world_ee = Rz(yaw) diag(1, -1, -1): the yaw is that of the first column.
    w, x, y, z = ee_quat
    yaw = math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))
    return abs(wrap_angle(yaw - pl.pad_yaw - pl.place_tcp_yaw)) < math.radians(3)


def ensure_precision_demos(cfg) -> tuple[list[Path], list[tuple[float, float]], bool]:
    """The 6 demos (2 per configuration), recording missing or stale ones (demo k tries seeds
    k, k + 6, k + 12 until the scripted demonstrator succeeds): their paths, their placement
    offsets (pad frame, mm) and whether any was recorded now."""
    from robotap.demo_format import write_demo
    from robotap.sim.demonstrator import episode_to_demo, run_episode
    from robotap.sim.evaluation.episodes import demos_dir
    from robotap.sim.evaluation.precision import (
        DEMO_PLACEMENTS,
        DEMOS_PER_PLACEMENT,
        demo_placement,
    )
    from robotap.sim.physics import build_world
    from robotap.sim.tasks import make_task

    folder = demos_dir(cfg)
    count = len(DEMO_PLACEMENTS) * DEMOS_PER_PLACEMENT
    task = make_task("pick_place")
    physics = build_world(cfg.sim, task.add_objects)
    paths = []
    recorded = False
    try:
        for k in range(count):
            path = folder / f"pick_place_{k:04d}.npz"
            if not (path.exists() and _demo_matches(path, k, physics)):
                task.placement = demo_placement(k)
                for seed in (k, k + count, k + 2 * count):
                    t0 = time.perf_counter()
                    result = run_episode(physics, task, seed, render=True)
                    print(f"demo {k} (configuration {k // DEMOS_PER_PLACEMENT}, seed {seed}): "
                          f"{'ok' if result.success else 'failed'}, "
                          f"{result.score['placement_error_mm']:.1f} mm, "
                          f"{time.perf_counter() - t0:.0f} s", flush=True)
                    if result.success:
                        write_demo(path, episode_to_demo(result, physics))
                        recorded = True
                        break
                else:
                    raise RuntimeError(f"the scripted demonstrator failed demo {k} three times")
            paths.append(path)
        offsets = demo_offsets(paths, physics)
    finally:
        physics.close()
    return paths, offsets, recorded


async def run_protocol(cfg, args) -> dict:
    import msgspec

    from robotap.sim.evaluation.episodes import open_world_and_plan, run_one_episode
    from robotap.sim.evaluation.precision import CONDITIONS

    demo_paths, demo_xy, recorded = ensure_precision_demos(cfg)
    if recorded:  # a plan from other demos would be stale
        cfg = msgspec.structs.replace(
            cfg, episodes=msgspec.structs.replace(cfg.episodes, rebuild_plan=True))
    world, tracker, plan = open_world_and_plan(cfg, demo_paths)
    actors = [a for a in cfg.runtime.actors if args.record or a != "monitor"]
    run_root = Path(cfg.runtime.runs_dir) / "precision_pick_place"
    results: dict = {"demos": [{"path": str(p), "x_mm": x, "y_mm": y}
                               for p, (x, y) in zip(demo_paths, demo_xy, strict=True)],
                     "runs": {}}
    t_start = time.perf_counter()
    try:
        for name in args.conditions:
            world.task.placement = CONDITIONS[name]
            runs = []
            for r in range(args.runs):
                seed = FIRST_SEED[name] + r
                t0 = time.perf_counter()
                outcome = await run_one_episode(cfg, actors, world, tracker, plan, seed,
                                                run_root)
                x, y = world.task.placement_offset_mm(world.physics)
                placed = bool(on_pad_footprint(x, y) and world.task.on_target(world.physics)
                              and world.task.released(world.physics, "cube"))
                runs.append({"seed": seed, "x_mm": x, "y_mm": y, "placed": placed,
                             "success": outcome.success, "plan_outcome": outcome.plan_outcome,
                             "reason": outcome.reason, "sim_s": outcome.sim_seconds,
                             "wall_s": time.perf_counter() - t0})
                print(f"{name} {r + 1}/{args.runs} seed {seed}: "
                      f"{'SUCCESS' if outcome.success else 'FAILURE'} "
                      f"{'placed' if placed else 'not on the pad'} x {x:+.1f} y {y:+.1f} mm | "
                      f"plan {outcome.plan_outcome} ({outcome.reason}) | "
                      f"{outcome.sim_seconds:.0f} s sim, {runs[-1]['wall_s']:.0f} s wall",
                      flush=True)
            results["runs"][name] = runs
            save_results(args.out, cfg, args, results, time.perf_counter() - t_start)
    finally:
        world.physics.close()
    results["wall_s"] = time.perf_counter() - t_start
    return results


def save_results(out: Path, cfg, args, results: dict, wall_s: float) -> None:
    import msgspec

    from robotap.atomic import write_atomic

    payload = {"bench": "precision", "tracker": args.tracker, "runs_per_condition": args.runs,
               "oracle": msgspec.to_builtins(cfg.tracker.oracle), "wall_s": wall_s, **results}
    write_atomic(out, json.dumps(payload, indent=1).encode())


def on_pad_footprint(x_mm: float, y_mm: float) -> bool:
    """The cube's centre is over the pad: the task's height test alone also passes for a cube
    lying on the table, 4 mm below the pad's top (within its 4 mm tolerance)."""
    from robotap.sim.tasks.pick_place import PAD_HALF

    return abs(x_mm) <= 1000 * PAD_HALF[0] and abs(y_mm) <= 1000 * PAD_HALF[1]


def condition_stats(results: dict):
    import numpy as np

    from robotap.sim.evaluation.precision import placement_stats

    stats = {"demos": placement_stats(np.array([[d["x_mm"], d["y_mm"]]
                                                for d in results["demos"]]))}
    for name, runs in results["runs"].items():
        placed = [[r["x_mm"], r["y_mm"]] for r in runs
                  if r["placed"] and on_pad_footprint(r["x_mm"], r["y_mm"])]
        stats[name] = placement_stats(np.array(placed))
    return stats


def print_table(results: dict, args) -> None:
    from robotap.sim.evaluation.precision import CONDITION_LABELS, paper_stats

    stats = condition_stats(results)
    print()
    print(f"Placement precision, pick_place in simulation, tracker {args.tracker}, "
          f"{args.runs} runs per condition (paper: 30, a real gear, TAPIR)")
    print("mm in the pad's frame; statistics over the runs that left the cube on the pad")
    print()
    head = (f"{'':9s}{'n':>4s} {'x/mm':>7s} {'sd(x)':>6s} {'y/mm':>7s} {'sd(y)':>6s} "
            f"{'bias':>6s} {'spread':>6s} {'success':>8s} | {'paper x':>7s} {'sd(x)':>6s} "
            f"{'y':>6s} {'sd(y)':>6s} {'bias':>6s} {'spread':>6s}")
    print(head)
    print("-" * len(head))
    for name, s in stats.items():
        p = paper_stats(name)
        runs = results["runs"].get(name)
        succ = (f"{sum(r['success'] for r in runs)}/{len(runs)}" if runs is not None
                else "")
        print(f"{CONDITION_LABELS[name]:9s}{s.n:>4d} {s.mean_x:>7.2f} {s.std_x:>6.2f} "
              f"{s.mean_y:>7.2f} {s.std_y:>6.2f} {s.bias:>6.2f} {s.spread:>6.2f} {succ:>8s} | "
              f"{p.mean_x:>7.2f} {p.std_x:>6.2f} {p.mean_y:>6.2f} {p.std_y:>6.2f} "
              f"{p.bias:>6.2f} {p.spread:>6.2f}")
    print("-" * len(head))
    print("bias = |(mean x, mean y)|, spread = sqrt((sd(x)^2 + sd(y)^2) / 2); success = the "
          "task's test (< 15 mm, resting on the pad, released)")
    for name, runs in results["runs"].items():
        missed = [r for r in runs
                  if not (r["placed"] and on_pad_footprint(r["x_mm"], r["y_mm"]))]
        if missed:
            why = ", ".join(f"seed {r['seed']}: {r['plan_outcome']} ({r['reason']})"
                            for r in missed[:5])
            print(f"{CONDITION_LABELS[name]}: {len(missed)} not on the pad: {why}"
                  f"{' ...' if len(missed) > 5 else ''}")


COLOURS = {"demos": (40, 40, 40), "near": (200, 120, 0), "far": (0, 140, 0),
           "rotated": (0, 0, 210)}  # BGR


def scatter_png(results: dict, title: str, size: int = 640) -> bytes:
    """The placements (cube relative to the pad centre, pad frame, mm) as a PNG scatter plot,
    one colour per condition, like the paper's Fig. 6."""
    import cv2
    import numpy as np

    points = {"demos": [(d["x_mm"], d["y_mm"]) for d in results["demos"]]}
    for name, runs in results["runs"].items():
        points[name] = [(r["x_mm"], r["y_mm"]) for r in runs
                        if r["placed"] and on_pad_footprint(r["x_mm"], r["y_mm"])]
    every = np.array([p for v in points.values() for p in v] or [(0.0, 0.0)])
    half = max(10.0, 5.0 * math.ceil(float(np.abs(every).max()) * 1.1 / 5.0))
    img = np.full((size, size, 3), 255, np.uint8)
    m0, m1 = 60, size - 40  # plot area in pixels

    def px(x: float, y: float) -> tuple[int, int]:
        # +y up, like a plot (the pad's y axis)
        u = m0 + (x + half) / (2 * half) * (m1 - m0)
        v = m1 - (y + half) / (2 * half) * (m1 - m0)
        return int(round(u)), int(round(v))

    step = 5.0 if half <= 30 else 10.0
    k = -half
    while k <= half + 1e-9:
        colour = (150, 150, 150) if abs(k) < 1e-9 else (225, 225, 225)
        cv2.line(img, px(k, -half), px(k, half), colour, 1)
        cv2.line(img, px(-half, k), px(half, k), colour, 1)
        if abs(k / step - round(k / step)) < 1e-9:
            cv2.putText(img, f"{k:g}", (px(k, -half)[0] - 10, m1 + 15), cv2.FONT_HERSHEY_SIMPLEX,
                        0.35, (0, 0, 0), 1, cv2.LINE_AA)
            cv2.putText(img, f"{k:g}", (m0 - 35, px(-half, k)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX,
                        0.35, (0, 0, 0), 1, cv2.LINE_AA)
        k += step
    cv2.rectangle(img, px(-half, half), px(half, -half), (0, 0, 0), 1)
    for name, pts in points.items():
        for x, y in pts:
            if name == "demos":
                cv2.drawMarker(img, px(x, y), COLOURS[name], cv2.MARKER_CROSS, 12, 2)
            else:
                cv2.circle(img, px(x, y), 4, COLOURS[name], -1, cv2.LINE_AA)
    cv2.putText(img, title, (m0, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "x / mm (pad frame)", (size // 2 - 50, size - 8), cv2.FONT_HERSHEY_SIMPLEX,
                0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "y / mm", (2, 40), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for i, (name, pts) in enumerate(points.items()):
        cv2.putText(img, f"{name} ({len(pts)})", (m0 + 8 + 110 * i, 40),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, COLOURS[name], 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("OpenCV could not encode the scatter plot")
    return buf.tobytes()


def main(argv: list[str] | None = None) -> int:
    from robotap.config_loader import ConfigError
    from robotap.sim.evaluation.precision import CONDITIONS

    ap = argparse.ArgumentParser(prog="robotap-bench precision",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=30, help="runs per condition (paper: 30)")
    ap.add_argument("--tracker", choices=("oracle", "classical", "tapir"), default="oracle")
    ap.add_argument("--conditions", default=",".join(CONDITIONS),
                    help="comma-separated subset of " + ", ".join(CONDITIONS))
    ap.add_argument("--out", type=Path, default=Path("precision_results.json"))
    ap.add_argument("--png", type=Path, default=Path("precision_placements.png"))
    ap.add_argument("--demos-dir", default="demos/precision_pick_place")
    ap.add_argument("--plan", default="", help="plan file (default "
                    "cache/precision/pick_place_<tracker>.plan, built when missing)")
    ap.add_argument("--runs-dir", default="runs")
    ap.add_argument("--record", action="store_true",
                    help="keep the monitor actor (a Rerun recording per run)")
    ap.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                    help="override a value of configs/sim_pick_place.toml (repeatable)")
    ap.add_argument("--from-results", type=Path, default=None, metavar="JSON",
                    help="run nothing: print the table, plot and JSON line of an earlier "
                         "--out file")
    args = ap.parse_args(argv)
    args.conditions = [c for c in args.conditions.split(",") if c]
    unknown = [c for c in args.conditions if c not in CONDITIONS]
    if unknown or args.runs < 1:
        print(f"precision: unknown conditions {unknown} (known: {list(CONDITIONS)})"
              if unknown else f"precision: --runs must be >= 1, got {args.runs}",
              file=sys.stderr)
        return 2
    if args.from_results is not None:
        try:
            results = json.loads(args.from_results.read_text())
            args.tracker, args.runs = results["tracker"], results["runs_per_condition"]
        except (OSError, ValueError, KeyError) as exc:
            print(f"precision: --from-results {args.from_results}: {exc}", file=sys.stderr)
            return 2
    else:
        try:
            cfg = load_cfg(args)
        except ConfigError as exc:
            print(f"precision: {exc}", file=sys.stderr)
            return 2
        results = asyncio.run(run_protocol(cfg, args))
        save_results(args.out, cfg, args, results, results["wall_s"])
    print_table(results, args)
    from robotap.atomic import write_atomic

    write_atomic(args.png, scatter_png(
        results, f"pick_place placements, tracker {args.tracker}, {args.runs} runs/condition"))
    n_runs = sum(len(v) for v in results["runs"].values())
    print(f"wall time: {results['wall_s']:.0f} s ({results['wall_s'] / max(n_runs, 1):.1f} s "
          f"per run); results: {args.from_results or args.out}; scatter plot: {args.png}")

    stats = condition_stats(results)
    line: dict[str, object] = {"bench": "precision", "tracker": args.tracker, "runs": args.runs}
    for name in CONDITIONS:
        s = stats.get(name)
        line[f"{name}_bias_mm"] = None if s is None or s.n == 0 else round(s.bias, 2)
        line[f"{name}_spread_mm"] = None if s is None or s.n == 0 else round(s.spread, 2)
    line["success_rate"] = (round(sum(r["success"] for v in results["runs"].values()
                                      for r in v) / n_runs, 4) if n_runs else None)
    print(json.dumps(line))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
