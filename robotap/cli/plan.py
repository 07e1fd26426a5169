"""`robotap-plan`: build motion plans from demos, and run their steps alone.

Subcommands:
  build    --demos DIR --config TASK.toml --out plans/NAME.plan [--set key=value ...]
           the whole builder (dense tracking, segmentation, selection, stages) with the
           config's [tracker] and [planning]; writes the plan atomically plus its summary.
  show     PLAN [--demos DIR --png OUT_DIR]
           the stage table; with --demos, one PNG per servo/force stage with its active
           points (red) drawn on the goal frame of each demo (the paper's Fig. 3).
  cluster  --tracks TRACKS.npz --max-clusters K --out OUT.npz
           rigid-motion clustering of any point tracks (as the official colab does).
           Input keys: `tracks` [N, T, 2] float (x, y pixels), `visible` [N, T] bool,
           `image_size` (H, W); optional `episode_starts` [E] int.
           Output keys: `labels` [N] int (-1 = not clustered: visible in too few frames),
           `errors` [N] float (mean squared reprojection error per visible frame under the
           point's cluster, x/W, y/H units; NaN for -1), `sum_errors` [N, K_fin].
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import msgspec
import numpy as np

from robotap.algorithms.clustering import ClusterParams, cluster_tracks
from robotap.atomic import atomic_path
from robotap.planning.dense_tracking import default_workers


class InputError(ValueError):
    """A bad input file or argument; the message names the file and the key."""


def _load_tracks(path: Path) -> tuple[np.ndarray, np.ndarray, tuple[int, int], np.ndarray | None]:
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise InputError(f"{path}: not a readable .npz file ({err})") from err
    with data:
        missing = [k for k in ("tracks", "visible", "image_size") if k not in data.files]
        if missing:
            raise InputError(f"{path}: missing key(s) {missing}; has {sorted(data.files)}")
        tracks = np.asarray(data["tracks"])
        visible = np.asarray(data["visible"])
        size = np.asarray(data["image_size"]).ravel()
        starts = np.asarray(data["episode_starts"]) if "episode_starts" in data.files else None
    if tracks.ndim != 3 or tracks.shape[-1] != 2 or not np.issubdtype(tracks.dtype, np.number):
        raise InputError(f"{path}: 'tracks' must be numeric [N, T, 2]; got {tracks.dtype} {tracks.shape}")
    if visible.shape != tracks.shape[:2]:
        raise InputError(
            f"{path}: 'visible' must be [N, T] = {list(tracks.shape[:2])}; got {list(visible.shape)}"
        )
    if visible.dtype != bool:
        if not np.isin(visible, (0, 1)).all():
            raise InputError(f"{path}: 'visible' must be bool (or 0/1); got values of {visible.dtype}")
        visible = visible.astype(bool)
    if size.size != 2 or np.any(size <= 0):
        raise InputError(f"{path}: 'image_size' must be (H, W) > 0; got {size.tolist()}")
    return tracks.astype(np.float32), visible, (int(size[0]), int(size[1])), starts


def _save_npz(path: Path, **arrays: np.ndarray) -> None:
    """Write atomically: a temporary file in the same folder, then rename."""
    with atomic_path(path, ".npz") as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)


def cmd_cluster(args: argparse.Namespace) -> int:
    tracks, visible, image_size, starts = _load_tracks(Path(args.tracks))
    params = _planner_cluster_params() if args.preset == "planner" else ClusterParams()
    chosen = {name: getattr(args, name) for name in _CLUSTER_FLAGS if getattr(args, name) is not None}
    params = msgspec.structs.replace(params, **chosen)
    started = time.perf_counter()
    try:
        result = cluster_tracks(
            tracks, visible, image_size, args.max_clusters, params, seed=args.seed,
            final_clusters=args.final_clusters, episode_starts=starts,
            threads=default_workers(),
        )
    except ValueError as err:
        raise InputError(f"{args.tracks}: {err}") from err
    elapsed = time.perf_counter() - started
    _save_npz(Path(args.out), labels=result.labels, errors=result.errors,
              sum_errors=result.sum_errors)
    counts = np.bincount(result.labels[result.labels >= 0], minlength=result.num_clusters)
    print(f"clustered {tracks.shape[0]} tracks x {tracks.shape[1]} frames into "
          f"{result.num_clusters} clusters in {elapsed:.1f} s -> {args.out}")
    print("points per cluster:", " ".join(f"{k}:{c}" for k, c in enumerate(counts)),
          f"unassigned:{int((result.labels < 0).sum())}")
    return 0


def cmd_build(args: argparse.Namespace) -> int:
    from robotap.config import RuntimeConfig
    from robotap.config_loader import ConfigError, load_config
    from robotap.demo_format import DemoFormatError, list_demos
    from robotap.motion_plan import save_plan, summary_path
    from robotap.planning.build import PlanBuildError
    from robotap.sim.evaluation.plan_inputs import build_plan_for

    try:
        cfg = load_config(args.config, RuntimeConfig, args.overrides)
    except ConfigError as exc:
        raise InputError("\n".join(exc.problems)) from None
    demos = list_demos(args.demos)
    if not demos:
        raise InputError(f"--demos {args.demos}: no demo files (*.npz)")
    t0 = time.monotonic()
    timings: dict[str, float] = {}
    try:
        plan = build_plan_for(demos, cfg, timings=timings)
    except (PlanBuildError, DemoFormatError, ValueError) as exc:
        raise InputError(str(exc)) from None
    path = save_plan(args.out, plan)
    phases = ", ".join(f"{name} {seconds:.1f} s" for name, seconds in timings.items())
    print(f"wrote {path} ({len(plan.stages)} stages, {time.monotonic() - t0:.1f} s: {phases}); "
          f"summary in {summary_path(path)}")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from robotap.demo_format import list_demos, read_demo
    from robotap.motion_plan import PlanFileError, load_plan, summarize_plan

    try:
        plan = load_plan(args.plan)
    except PlanFileError as exc:
        raise InputError(str(exc)) from None
    print(summarize_plan(plan))
    if args.demos is None:
        return 0
    import cv2

    demos = {p.stem: p for p in list_demos(args.demos)}
    out = Path(args.png or "plan_stages")
    out.mkdir(parents=True, exist_ok=True)
    for i, stage in enumerate(plan.stages):
        segment = getattr(stage, "segment", None)
        if segment is None:
            continue
        _, tracks, vis = segment.arrays()
        tiles = []
        for d, name in enumerate(segment.demo_names or plan.demo_names):
            if name not in demos:
                continue
            demo = read_demo(demos[name])
            frame = segment.end_frames[d] if d < len(segment.end_frames) else len(demo) - 1
            image = np.ascontiguousarray(demo.frames[frame][..., ::-1])  # RGB -> BGR
            for (x, y), v in zip(tracks[d, -1], vis[d, -1], strict=True):
                if v > 0.5:
                    cv2.circle(image, (int(x), int(y)), 3, (40, 40, 255), -1)
            tiles.append(image)
        if tiles:
            path = out / f"stage_{i:02d}.png"
            cv2.imwrite(str(path), np.concatenate(tiles[:3], axis=1))
            print(f"stage {i} ({stage.name}): {path}")
    return 0


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0; got {value}")
    return value


def _planner_cluster_params() -> ClusterParams:
    from robotap.planning.build import PlanningSection

    return PlanningSection().cluster


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1; got {value}")
    return value


# ClusterParams fields with a command-line flag: (name, type, help).
_CLUSTER_FLAGS = {
    name: (name, kind, what) for name, kind, what in (
        ("steps_per_phase", _positive_int, "optimiser steps between split/delete events"),
        ("restarts", _positive_int, "independent fits; the lowest error is kept"),
        ("refine_steps", _non_negative_int, "steps of a plain fit after the last deletion"),
        ("frame_stride", _positive_int, "cluster every s-th frame of each episode"),
        ("max_points", _non_negative_int, "fit the network to at most this many points and "
                                          "assign the others (0 = all)"),
        ("loss_frames", _positive_int, "frames drawn at random for each step's loss"),
    )
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="robotap-plan", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    build = sub.add_parser("build", help="build a motion plan from demos")
    build.add_argument("--demos", required=True, type=Path, help="folder of demo .npz files")
    build.add_argument("--config", required=True, help="runtime config TOML ([tracker], [planning])")
    build.add_argument("--out", required=True, type=Path, help="the plan file to write")
    build.add_argument("--set", action="append", default=[], dest="overrides",
                       metavar="KEY=VALUE", help="override one config value (repeatable)")
    build.set_defaults(run=cmd_build)
    show = sub.add_parser("show", help="print a plan's stages (and draw its active points)")
    show.add_argument("plan", type=Path)
    show.add_argument("--demos", type=Path, default=None, help="demo folder, to draw the points")
    show.add_argument("--png", default=None, help="folder for the stage images")
    show.set_defaults(run=cmd_show)
    cluster = sub.add_parser("cluster", help="cluster point tracks by rigid motion")
    cluster.add_argument("--tracks", required=True, help="input .npz (tracks, visible, image_size)")
    cluster.add_argument("--max-clusters", required=True, type=_positive_int,
                         help="clusters reached by recursive splitting (K_max)")
    cluster.add_argument("--final-clusters", type=_positive_int, default=None,
                         help="clusters left after deleting over-segmented ones (default K_max)")
    cluster.add_argument("--out", required=True, help="output .npz (labels, errors, sum_errors)")
    cluster.add_argument("--preset", choices=("reference", "planner"), default="reference",
                         help="starting settings: the reference implementation's, or the plan "
                              "builder's (minutes, not hours, on a CPU; docs/planning.md)")
    planner = _planner_cluster_params()
    for name, kind, what in _CLUSTER_FLAGS.values():
        cluster.add_argument(f"--{name.replace('_', '-')}", dest=name, type=kind, default=None,
                             help=f"{what} (reference {getattr(ClusterParams(), name)}, "
                                  f"planner {getattr(planner, name)})")
    cluster.add_argument("--seed", type=int, default=0)
    cluster.set_defaults(run=cmd_cluster)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "final_clusters", None) and args.final_clusters > args.max_clusters:
        parser.error(f"--final-clusters {args.final_clusters} exceeds --max-clusters {args.max_clusters}")
    try:
        return args.run(args)
    except InputError as err:
        print(f"robotap-plan {args.command}: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
