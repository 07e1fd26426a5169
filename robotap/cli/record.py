"""`robotap-record --config FILE`: record demonstrations in robotap's demo format
(robotap/demo_format.py).

- A robot's record config (`configs/<robot>_record.toml`: its `[runtime] actors` include
  `recorder`): kinesthetic teaching. The devices open, and keys drive the recorder
  (`robotap/actors/recorder.py`): `r` starts a recording with the arm in its teaching mode
  (move it by hand), `r` again stops it and writes the demo, `g` toggles the gripper, `x`
  discards, `q` quits. Demos go to `[recorder] out_dir` (or `--out`).
- A simulated task's config (`configs/sim_<task>.toml`): scripted demonstrations; demo i uses
  seed `[sim].seed + i` and is written to `<out>/<task>_<seed>.npz` (`--out` required).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from robotap.demo_format import write_demo


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="robotap-record", description=__doc__.splitlines()[0])
    p.add_argument("--config", required=True, type=Path,
                   help="a robot's record config, or a sim config with a [sim] table")
    p.add_argument("--demos", type=int, default=6, help="scripted (sim) demonstrations to record")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (sim: required; robot: overrides [recorder] out_dir)")
    p.add_argument("--keep-failures", action="store_true",
                   help="sim: also write demos whose episode failed (default: skip them)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from robotap.config import RuntimeConfig
    from robotap.config_loader import ConfigError, load_config

    try:
        cfg = load_config(args.config, RuntimeConfig)
    except ConfigError as exc:
        for line in exc.problems:
            print(line, file=sys.stderr)
        return 2
    if "recorder" in cfg.runtime.actors:
        return teach(args)
    return scripted(args)


def teach(args: argparse.Namespace) -> int:
    """Kinesthetic recording: the runtime with the config's actors (camera, gripper, ft,
    recorder, ...) until the recorder quits."""
    from robotap.cli import runtime

    argv = ["--config", str(args.config)]
    if args.out is not None:
        argv += ["--set", f"recorder.out_dir={str(args.out)!r}".replace("'", '"')]
    return runtime.main(argv)


def scripted(args: argparse.Namespace) -> int:
    if args.demos < 1:
        print(f"robotap-record: --demos must be >= 1, got {args.demos}", file=sys.stderr)
        return 2
    if args.out is None:
        print("robotap-record: --out is needed for scripted sim demos", file=sys.stderr)
        return 2
    import robotap.sim  # noqa: F401  (headless GL before mujoco)
    from robotap.progress import Progress
    from robotap.sim.config import load_sim_config
    from robotap.sim.demonstrator import episode_to_demo, run_episode
    from robotap.sim.physics import build_world
    from robotap.sim.tasks import make_task

    try:
        cfg = load_sim_config(args.config)
    except (FileNotFoundError, ValueError) as e:
        print(f"robotap-record: {e}", file=sys.stderr)
        return 2
    task = make_task(cfg.task)
    physics = build_world(cfg, task.add_objects)
    written, failed = [], []
    bar = Progress(args.demos, f"recording {cfg.task}", "demos", every_s=0.0)
    for i in range(args.demos):
        seed = cfg.seed + i
        result = run_episode(physics, task, seed, render=True)
        if not result.success:
            failed.append(seed)
            if not args.keep_failures:
                bar.update(i + 1, f"seed {seed} failed")
                continue
        path = write_demo(args.out / f"{cfg.task}_{seed:04d}.npz", episode_to_demo(result, physics))
        written.append(path)
        bar.update(i + 1, ", ".join(f"{k} {v:.1f}" for k, v in result.score.items()))
    bar.close()
    physics.close()
    print(f"wrote {len(written)} demos to {args.out}" +
          (f"; episodes failed for seeds {failed}" if failed else ""))
    return 0 if written else 1


if __name__ == "__main__":
    raise SystemExit(main())
