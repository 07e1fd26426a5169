"""`robotap-replay RUN [--only tracker,sequencer,servo] [--plan PLAN] [--set key=value ...]`:
re-run actors of a recorded run (a folder with `bus.log`: `runtime.bus_log = true`) against
the inputs they received, and print where their outputs differ from the recorded ones
(robotap/replay.py). `--set` changes the run's config first (a gain, a threshold), to see
what that change would have done. Exit 0 when identical, 1 when different, 2 bad input."""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="robotap-replay", description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="run folder with bus.log (and config.json here or one up)")
    p.add_argument("--only", default="tracker,sequencer,servo",
                   help="actors to re-run (comma-separated; default tracker,sequencer,servo)")
    p.add_argument("--plan", type=Path, default=None,
                   help="plan file (default: the run config's plan)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import msgspec

    from robotap.actor_registry import Resources, build_actor
    from robotap.actors.base import ActorContext
    from robotap.bus import FakeBus
    from robotap.config import RuntimeConfig, plan_path
    from robotap.config_loader import ConfigError, load_config_data
    from robotap.motion_plan import PlanFileError, load_plan
    from robotap.replay import ReplayClock, replay, run_folder_files
    from robotap.runlog import RunLogError, RunLogReader

    try:
        log_path, config_path = run_folder_files(args.run)
        cfg = load_config_data(json.loads(config_path.read_text()), str(config_path),
                               RuntimeConfig, args.overrides)
        plan = load_plan(args.plan or cfg.plan.path or plan_path(cfg))
        reader = RunLogReader(log_path)
        records = list(reader)
    except (FileNotFoundError, PlanFileError, RunLogError, json.JSONDecodeError,
            msgspec.ValidationError) as exc:
        print(f"robotap-replay: {exc}", file=sys.stderr)
        return 2
    except ConfigError as exc:
        for line in exc.problems:
            print(f"robotap-replay: {line}", file=sys.stderr)
        return 2
    if not records:
        print(f"robotap-replay: {log_path} holds no messages", file=sys.stderr)
        return 2
    names = [n for n in args.only.split(",") if n]
    if "tracker" in names and cfg.tracker.backend == "oracle":
        print("robotap-replay: the oracle tracker reads the simulator's state, which a bus log "
              "does not hold; replay a run with a camera-only tracker", file=sys.stderr)
        return 2

    async def go():
        bus, clock = FakeBus(cfg.bus.namespace), ReplayClock(start_ns=records[0].t_ns)
        from robotap.config import DevicesSection

        sim = isinstance(cfg.devices, DevicesSection)
        res = Resources(plan=plan, clock=clock,
                        perception_latency_s=cfg.sim.perception_latency_s if sim else 0.0,
                        run_dir=args.run)
        if "tracker" in names:
            from robotap.tracking.factory import make_tracker

            res.tracker = make_tracker(cfg.tracker)
        ctx = ActorContext(bus, clock)
        actors = [build_actor(n, ctx, cfg, res) for n in names]
        return await replay(records, actors, bus, clock)

    try:
        report = asyncio.run(go())
    except ValueError as exc:
        print(f"robotap-replay: {exc}", file=sys.stderr)
        return 2
    if reader.truncated:
        print(f"robotap-replay: {log_path} ends inside a message (the run was killed); "
              "replayed what is there")
    print(report.table())
    print(json.dumps({"replay": str(args.run), "actors": report.actors,
                      "identical": report.identical,
                      "topics": {t.key: {"recorded": t.recorded, "replayed": t.replayed,
                                         "agreeing_prefix": t.agreeing_prefix}
                                 for t in report.topics}}))
    return 0 if report.identical else 1


if __name__ == "__main__":
    raise SystemExit(main())
