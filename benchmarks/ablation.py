"""The paper's simulated controller ablation (appendix "Simulated ablations", table
`sim_results`): success rate of four controller variants on the same camera trajectories.

    robotap-bench ablation [--trajectories N] [--tracker oracle|classical|tapir] [--jobs J]
                           [--out results.json]

Scene, trajectories and success criterion: `robotap/sim/evaluation/servo_bench/` (a free camera over one
of 20 procedural objects, 24 motions each, backgrounds differing between demo, query video and
controller run; 256 x 256 frames). N trajectories are spread over the 480
(`trajectories.spread_indices`), each run with all four variants; the work is spread over J
processes (default: all cores), each with its own MuJoCo scene and GL context. The oracle
tracker's noise imitates a real tracker (`--oracle-noise-px`, `--oracle-outliers`,
`--oracle-dropout`). The table gives success rate +- binomial standard error next to the
paper's figures (TAPIR in the paper; the tracker used here is named in the output). The
per-trajectory results go to `--out` as JSON (written atomically); the last line printed is
one JSON object of headline figures.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import multiprocessing
import os
import sys
import time
from pathlib import Path

import msgspec
from tqdm import tqdm

from robotap.algorithms.servo import ServoGains
from robotap.atomic import write_atomic
from robotap.sim.evaluation.servo_bench import runner, trajectories
from robotap.sim.oracle import OracleConfig

PAPER = {  # table sim_results: success %, standard error
    "full": (83.8, 1.7),
    "six_dof": (37.5, 2.2),
    "single_direction": (61.3, 2.2),
    "no_ortho": (74.6, 2.0),
}


def success_rate(results: list[runner.TrajectoryResult], variant: str) -> tuple[float, float]:
    """(rate in [0, 1], binomial standard error) of `variant` over `results`."""
    wins = [r.success for t in results for r in t.runs if r.variant == variant]
    n = len(wins)
    if n == 0:
        return math.nan, math.nan
    p = sum(wins) / n
    return p, math.sqrt(p * (1 - p) / n)


def paired_gap(results: list[runner.TrajectoryResult], variant: str,
               reference: str = "full") -> tuple[float, float, int, int]:
    """Success of `reference` minus `variant` on the same trajectories: (mean gap, its standard
    error, trajectories only the reference won, trajectories only the variant won). Paired,
    so the error is that of the difference, not of each rate."""
    gaps = []
    for t in results:
        by = {r.variant: r.success for r in t.runs}
        if variant in by and reference in by:
            gaps.append(int(by[reference]) - int(by[variant]))
    if not gaps:
        return math.nan, math.nan, 0, 0
    g = [float(x) for x in gaps]
    mean = sum(g) / len(g)
    var = sum((x - mean) ** 2 for x in g) / max(len(g) - 1, 1)
    return mean, math.sqrt(var / len(g)), gaps.count(1), gaps.count(-1)


def _outcomes(results: list[runner.TrajectoryResult], variant: str) -> str:
    counts: dict[str, int] = {}
    for t in results:
        for r in t.runs:
            if r.variant == variant:
                counts[r.outcome] = counts.get(r.outcome, 0) + 1
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))


def worker_environment(tracker: str, jobs: int, environ: dict[str, str]) -> dict[str, str]:
    """The variables to set before spawning `jobs` workers: TAPIR workers share one GPU, and
    JAX's default preallocation (75 % of its memory per process) would leave the second
    worker nothing, so each gets 0.9 / jobs of it unless the user chose already."""
    if tracker != "tapir" or jobs <= 1:
        return {}
    if "XLA_PYTHON_CLIENT_MEM_FRACTION" in environ or "XLA_PYTHON_CLIENT_PREALLOCATE" in environ:
        return {}
    return {"XLA_PYTHON_CLIENT_MEM_FRACTION": f"{0.9 / jobs:.3f}"}


def print_table(results: list[runner.TrajectoryResult], config: runner.BenchConfig) -> None:
    n = len(results)
    tracker = config.tracker
    if tracker == "oracle":
        o = config.oracle
        tracker = (f"oracle (noise {o.noise_px:g} px, outliers {100 * o.outlier_prob:g} %, "
                   f"dropout {100 * o.dropout_prob:g} %)")
    h, w = config.image_size
    print(f"Simulated controller ablation: {n} trajectories x {len(config.variants)} variants, "
          f"tracker {tracker}, {w}x{h} frames")
    print(f"success: {config.tolerance.describe()}; object centre within +-"
          f"{config.image_half_range:g} of the 0.70 image half-width"
          + (f"; camera pitched {config.mount_pitch_deg:g} deg on the end effector"
             if config.mount_pitch_deg else "")
          + (f"; end-effector origin at {config.tool_point_m} m of the camera frame"
             if any(config.tool_point_m) else "")
          + (f"; {100 * config.background_queries:g} % of the queries anywhere in the frame"
             if config.background_queries else ""))
    g = config.gains
    print(f"gains: translation {g.translation:g}, z {g.z:g}, rotation {g.rotation:g}, "
          f"tilt {g.tilt:g}"
          + (f"; least-squares damping {config.damping:g}" if config.damping else "")
          + ("; outlier rejection on (the runtime's extension)" if config.reject_outliers
             else ""))
    print()
    print(f"{'':30s} {'Simulation success rate':>24s} {'paper (TAPIR)':>15s} "
          f"{'full minus row (paired)':>26s}   outcomes")
    print("-" * 120)
    for name in config.variants:
        p, se = success_rate(results, name)
        paper = PAPER.get(name)
        paper_s = f"{paper[0]:.1f} +- {paper[1]:.1f}" if paper else ""
        gap_s = ""
        if name != "full" and "full" in config.variants:
            gap, gse, only_full, only_row = paired_gap(results, name)
            gap_s = f"{100 * gap:+.1f} +- {100 * gse:.1f} ({only_full}/{only_row})"
        print(f"{runner.VARIANT_LABELS.get(name, name):30s} {100 * p:>16.1f} +- {100 * se:<4.1f}"
              f" {paper_s:>15s} {gap_s:>26s}   {_outcomes(results, name)}")
    print("-" * 120)
    print("(paired: the mean of full's minus the row's success per trajectory, +- its standard "
          "error; in brackets the trajectories only full won / only the row won)")
    # The paper notes the ablated variants suffer most under large changes of scale.
    big = [t for t in results if t.scale_change >= 2.0]
    small = [t for t in results if t.scale_change < 2.0]
    print(f"by scale change: {'':9s}" + "".join(
        f"{name:>18s}" for name in config.variants))
    for label, subset in ((f"< 2x   (n={len(small)})", small), (f">= 2x  (n={len(big)})", big)):
        cells = []
        for name in config.variants:
            p, se = success_rate(subset, name)
            cells.append(f"{100 * p:>10.1f} +- {100 * se:<4.1f}" if subset else f"{'-':>18s}")
        print(f"  {label:24s}" + "".join(cells))
    seconds = sum(t.seconds for t in results)
    print(f"compute: {seconds:.0f} s of worker time, {seconds / max(n, 1):.1f} s per trajectory "
          "(all variants)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="robotap-bench ablation",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--trajectories", type=int, default=trajectories.NUM_TRAJECTORIES,
                    help=f"how many of the {trajectories.NUM_TRAJECTORIES} trajectories")
    ap.add_argument("--tracker", choices=("oracle", "classical", "tapir"), default="oracle")
    ap.add_argument("--checkpoint", default=os.environ.get("ROBOTAP_TAPIR_CHECKPOINT", ""),
                    help="TAPIR checkpoint for --tracker tapir (default: "
                         "$ROBOTAP_TAPIR_CHECKPOINT)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                    help="worker processes (default: all cores)")
    ap.add_argument("--out", type=Path, default=Path("ablation_results.json"),
                    help="JSON file for the per-trajectory results")
    ap.add_argument("--seed", type=int, default=0, help="dataset seed")
    ap.add_argument("--oracle-noise-px", type=float, default=1.0)
    ap.add_argument("--oracle-outliers", type=float, default=0.005,
                    help="oracle: probability per point and frame of a random pixel "
                         "reported visible")
    ap.add_argument("--oracle-dropout", type=float, default=0.05,
                    help="oracle: probability per point and frame of a false occlusion")
    g = runner.BENCH_GAINS
    ap.add_argument("--gains", default=f"{g.translation:g},{g.z:g},{g.rotation:g},{g.tilt:g}",
                    help="servo gains translation,z,rotation,tilt (default: the bench's, "
                         "each axis closing half its error per step at 0.2 m; a diagnostic "
                         "knob: the ratio of translation to rotation per step decides what "
                         "orthogonalisation changes, see docs/ablation.md)")
    ap.add_argument("--image-range", type=float, default=trajectories.IMAGE_HALF_RANGE,
                    help="the object's centre at a trajectory's ends lies within +-this in "
                         "true normalised coordinates (image half-width 0.70; default "
                         f"{trajectories.IMAGE_HALF_RANGE:g})")
    ap.add_argument("--rotation-axis-offset", type=float, default=0.0, metavar="M",
                    help="execute the commanded rotation about an axis M metres along the "
                         "camera's y instead of the camera centre (a wrist camera beside the "
                         "flange; default 0): adds (0, M, 0) to --tool-point")
    ap.add_argument("--damping", type=float, default=0.0, metavar="L",
                    help="Levenberg-Marquardt damping of every variant's solve, relative to "
                         "trace(J^T J)/dof (default 0: exact least squares)")
    ap.add_argument("--reject-outliers", action="store_true",
                    help="every variant drops the points off the robust similarity between "
                         "current and goal points, as the runtime does "
                         "(servo.selection.reject_outliers; the paper's controller does not)")
    ap.add_argument("--mount-pitch", type=float, default=0.0, metavar="DEG",
                    help="the command is an end-effector twist and the camera is pitched DEG "
                         "on the look-down end effector, as a wrist camera looking forward at "
                         "the fingers (default 0: the camera's own twist)")
    ap.add_argument("--tool-point", default="0,0,0", metavar="X,Y,Z",
                    help="the end effector's origin (its rotation centre) in the camera frame, "
                         "m (default 0,0,0)")
    ap.add_argument("--background-queries", type=float, default=0.0, metavar="F",
                    help="sample this fraction of the query points anywhere in the frame, "
                         "background included, as the paper does (its background changes "
                         "between videos, so they have no counterpart; default 0: all on the "
                         "object)")
    ap.add_argument("--variants", default=",".join(runner.VARIANTS),
                    help="comma-separated subset of " + ", ".join(runner.VARIANTS))
    args = ap.parse_args(argv)

    variants = tuple(v for v in args.variants.split(",") if v)
    unknown = [v for v in variants if v not in runner.VARIANTS]
    if unknown:
        print(f"ablation: unknown variants {unknown}; known: {list(runner.VARIANTS)}",
              file=sys.stderr)
        return 2
    try:
        kt, kz, kr, ktilt = (float(x) for x in args.gains.split(","))
        if min(kt, kz, kr, ktilt) < 0:
            raise ValueError("a gain is negative")
        gains = ServoGains(translation=kt, z=kz, rotation=kr, tilt=ktilt)
    except ValueError as exc:
        print(f"ablation: --gains {args.gains!r}: four comma-separated non-negative numbers "
              f"expected ({exc})", file=sys.stderr)
        return 2
    if not 0.0 <= args.background_queries <= 1.0:
        print(f"ablation: --background-queries {args.background_queries} outside [0, 1]",
              file=sys.stderr)
        return 2
    try:
        tool_point = tuple(float(x) for x in args.tool_point.split(","))
        if len(tool_point) != 3:
            raise ValueError(f"{len(tool_point)} numbers")
    except ValueError as exc:
        print(f"ablation: --tool-point {args.tool_point!r}: three comma-separated numbers "
              f"(m, camera frame) expected ({exc})", file=sys.stderr)
        return 2
    tool_point = (tool_point[0], tool_point[1] + args.rotation_axis_offset, tool_point[2])
    if args.damping < 0:
        print(f"ablation: --damping {args.damping} is negative", file=sys.stderr)
        return 2
    if not -60.0 <= args.mount_pitch <= 60.0:
        print(f"ablation: --mount-pitch {args.mount_pitch} outside [-60, 60] deg",
              file=sys.stderr)
        return 2
    if not 0 < args.image_range < 0.70:
        print(f"ablation: --image-range {args.image_range} outside (0, 0.70)", file=sys.stderr)
        return 2
    try:
        indices = trajectories.spread_indices(args.trajectories)
        oracle = OracleConfig(noise_px=args.oracle_noise_px, outlier_prob=args.oracle_outliers,
                              dropout_prob=args.oracle_dropout)
    except ValueError as exc:
        print(f"ablation: {exc}", file=sys.stderr)
        return 2
    if args.tracker == "tapir":
        # Fail before starting workers: without weights TAPIR cannot run at all.
        from robotap.tracking.factory import TrackerSection, checkpoint_path

        try:
            path = checkpoint_path(TrackerSection(backend="tapir", checkpoint=args.checkpoint))
        except ValueError as exc:
            print(f"ablation: --tracker tapir: {exc} (pass --checkpoint PATH or set "
                  "ROBOTAP_TAPIR_CHECKPOINT)", file=sys.stderr)
            return 2
        if not path.exists():
            print(f"ablation: --tracker tapir: checkpoint {path} does not exist",
                  file=sys.stderr)
            return 2
    config = runner.BenchConfig(tracker=args.tracker, checkpoint=args.checkpoint,
                                oracle=oracle, dataset_seed=args.seed, variants=variants,
                                gains=gains, image_half_range=args.image_range,
                                mount_pitch_deg=args.mount_pitch, tool_point_m=tool_point,
                                damping=args.damping, reject_outliers=args.reject_outliers,
                                background_queries=args.background_queries)

    t0 = time.perf_counter()
    results: list[runner.TrajectoryResult] = []
    # A function of an importable module: this file runs as `robotap_bench`, which spawned
    # workers cannot import.
    job = functools.partial(runner.run_trajectory, config=config)
    bar = tqdm(total=len(indices), desc="trajectories", unit="traj", file=sys.stderr)
    try:
        if args.jobs <= 1:
            for i in indices:
                results.append(job(i))
                bar.update()
        else:
            # spawn: each worker makes its own GL context (a forked one would share ours).
            os.environ.update(worker_environment(args.tracker, args.jobs, dict(os.environ)))
            ctx = multiprocessing.get_context("spawn")
            with ctx.Pool(min(args.jobs, len(indices))) as pool:
                for res in pool.imap_unordered(job, indices):
                    results.append(res)
                    bar.update()
    finally:
        bar.close()
    results.sort(key=lambda t: t.index)
    wall = time.perf_counter() - t0

    print_table(results, config)
    print(f"wall time: {wall:.0f} s with {max(1, min(args.jobs, len(indices)))} processes")
    rates = {name: success_rate(results, name) for name in variants}
    payload = {
        "bench": "ablation",
        "config": msgspec.to_builtins(config),
        "tolerance": config.tolerance.describe(),
        "wall_s": wall,
        "summary": {name: {"success": p, "se": se} for name, (p, se) in rates.items()},
        "paired_gap_vs_full": {name: dict(zip(("gap", "se", "only_full", "only_variant"),
                                              paired_gap(results, name), strict=True))
                               for name in variants if name != "full" and "full" in variants},
        "paper": {name: {"success": v[0] / 100, "se": v[1] / 100} for name, v in PAPER.items()},
        "trajectories": msgspec.to_builtins(results),
    }
    write_atomic(args.out, json.dumps(payload, indent=1).encode())
    print(f"results: {args.out}")
    line: dict[str, object] = {"bench": "ablation", "n": len(results), "tracker": args.tracker}
    for name in runner.VARIANTS:
        if name in rates:
            line[name] = round(rates[name][0], 4)
    line["se"] = {name: round(se, 4) for name, (_, se) in rates.items()}
    if args.image_range != trajectories.IMAGE_HALF_RANGE:
        line["image_range"] = args.image_range
    if args.rotation_axis_offset:
        line["rotation_axis_offset_m"] = args.rotation_axis_offset
    if args.damping:
        line["damping"] = args.damping
    if args.reject_outliers:
        line["reject_outliers"] = True
    if args.mount_pitch:
        line["mount_pitch_deg"] = args.mount_pitch
    if any(tool_point) and tool_point != (0.0, args.rotation_axis_offset, 0.0):
        line["tool_point_m"] = list(tool_point)
    if args.background_queries:
        line["background_queries"] = args.background_queries
    if gains != runner.BENCH_GAINS:
        line["gains"] = [kt, kz, kr, ktilt]
    if args.tracker == "oracle":
        line["oracle"] = {"noise_px": oracle.noise_px, "outliers": oracle.outlier_prob,
                          "dropout": oracle.dropout_prob}
    print(json.dumps(line))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
