"""`robotap-record --config configs/sim_<task>.toml --demos 6 --out demos/<task>`: record
scripted demonstrations in the simulator, in robotap's demo format (robotap/demo_format.py).

Demo i uses seed `[sim].seed + i` and is written to `<out>/<task>_<seed>.npz`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from robotap.demo_format import write_demo


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="robotap-record", description=__doc__.splitlines()[0])
    p.add_argument("--config", required=True, type=Path, help="TOML file with a [sim] table")
    p.add_argument("--demos", type=int, default=6, help="number of demonstrations")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--keep-failures", action="store_true",
                   help="also write demos whose episode failed (default: skip them)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.demos < 1:
        print(f"robotap-record: --demos must be >= 1, got {args.demos}", file=sys.stderr)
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
