"""`robotap-runtime`: start the configured actors in this process and run them.

    robotap-runtime --config FILE [--only ACTOR,...] [--connect EP] [--listen EP]
                    [--set key=value ...] [--duration S] [--log-level LEVEL]

All actors in `runtime.actors` run in one process unless `--only` picks some of them; the
others then run in other processes joined over zenoh (`--listen` on one, `--connect` on the
rest). While running it prints a status line; at the end, a summary per topic (published,
received, dropped, decode errors), restarts and protective stops.

Exit codes:
  0  the run ended normally (duration reached, all actors done, or SIGINT/SIGTERM)
  1  the run ended with a failure (an actor exhausted its restarts, a protective stop, or a
     failed task outcome)
  2  bad command line or config (one line per problem on stderr)
  3  could not start (bus, driver or model could not be opened)
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import sys

from robotap.actor_registry import ACTORS, HARDWARE
from robotap.atomic import write_atomic
from robotap.config import RuntimeConfig
from robotap.config_loader import ConfigError, load_config
from robotap.runtime import RunReport, StartupError, effective_config_json, new_run_dir, run
from robotap.scheduling import SchedulingError, apply_priority

EXIT_OK, EXIT_FAILED, EXIT_CONFIG, EXIT_START = 0, 1, 2, 3


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="robotap-runtime", description="Run RoboTAP actors.",
        epilog="exit codes: 0 ok, 1 run failed, 2 bad config/usage, 3 could not start")
    ap.add_argument("--config", required=True, help="runtime config TOML")
    ap.add_argument("--only", default="", help="comma-separated actors to run in this process")
    ap.add_argument("--connect", action="append", default=[], metavar="EP",
                    help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    ap.add_argument("--listen", action="append", default=[], metavar="EP",
                    help="zenoh endpoint to listen on (repeatable)")
    ap.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                    help="override one config value, e.g. --set servo.gain=0.5 (repeatable)")
    ap.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    ap.add_argument("--log-level", default=None, help="DEBUG, INFO, WARNING or ERROR")
    ap.add_argument("--print-config", action="store_true",
                    help="print the effective config (files, includes, --set merged) as JSON "
                         "and exit")
    return ap.parse_args(argv)


def resolve_config(args: argparse.Namespace) -> tuple[RuntimeConfig, list[str]]:
    """The config with command-line overrides applied, and the actors this process runs."""
    overrides = list(args.overrides)
    if args.connect:
        overrides.append(f"bus.connect={args.connect!r}".replace("'", '"'))
    if args.listen:
        overrides.append(f"bus.listen={args.listen!r}".replace("'", '"'))
    if args.duration is not None:
        overrides.append(f"runtime.duration_s={args.duration}")
    if args.log_level:
        overrides.append(f"runtime.log_level={args.log_level.upper()!r}".replace("'", '"'))
    cfg = load_config(args.config, RuntimeConfig, overrides)
    problems = [f"{args.config}: $.runtime.actors[{i}]: unknown actor {name!r} "
                f"(known: {', '.join(sorted(ACTORS))})"
                for i, name in enumerate(cfg.runtime.actors) if name not in ACTORS]
    actors = list(cfg.runtime.actors)
    if args.only:
        only = [a.strip() for a in args.only.split(",") if a.strip()]
        problems += [f"--only: {a!r} is not among runtime.actors {cfg.runtime.actors}"
                     for a in only if a not in cfg.runtime.actors]
        actors = [a for a in actors if a in only]
    if problems:
        raise ConfigError(problems)
    return cfg, actors


def print_summary(report: RunReport, out=sys.stdout) -> None:
    print(f"run ended after {report.seconds:.1f} s: {report.stop_reason}", file=out)
    print(f"{'topic':<24} {'published':>10} {'received':>10} {'superseded':>10} {'dropped':>8} "
          f"{'decode err':>10}", file=out)
    for key, s in sorted(report.topics.items()):
        print(f"{key:<24} {s['published']:>10} {s['received']:>10} {s['superseded']:>10} "
              f"{s['dropped']:>8} {s['decode_errors']:>10}", file=out)
    print("restarts: " + (", ".join(f"{k} {v}" for k, v in report.restarts.items()) or "none"),
          file=out)
    for reason in report.protective_stops:
        print(f"PROTECTIVE STOP: {reason}", file=out)
    if report.plan_outcome:
        print(f"plan {report.plan_outcome}: {report.plan_reason}", file=out)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        cfg, actors = resolve_config(args)
    except ConfigError as exc:
        for line in exc.problems:
            print(line, file=sys.stderr)
        return EXIT_CONFIG
    if args.print_config:
        sys.stdout.write(effective_config_json(cfg).decode())
        return EXIT_OK
    sys.setswitchinterval(cfg.runtime.gil_switch_interval_s)
    try:
        # Before any thread exists (zenoh's, the Rerun logger's): they inherit it.
        scheduling = apply_priority(cfg.runtime.priority)
    except SchedulingError as exc:
        print(f"robotap-runtime: {exc}", file=sys.stderr)
        return EXIT_START
    logging.basicConfig(level=cfg.runtime.log_level.upper(),
                        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")
    if not actors:
        print("robotap-runtime: no actors to run", file=sys.stderr)
        return EXIT_CONFIG
    print(f"robotap-runtime: actors {', '.join(actors)}; bus {cfg.bus.backend} "
          f"mode={cfg.bus.mode} listen={cfg.bus.listen} connect={cfg.bus.connect} "
          f"namespace={cfg.bus.namespace}"
          + (f"; scheduling {scheduling}" if scheduling else ""), flush=True)
    if "arm" in actors:
        print(f"robotap-runtime: release a protective stop from this host with "
              f"`kill -USR1 {os.getpid()}`", flush=True)
    # Episodes are run by the process that owns the simulated world; a process with only
    # "brain" actors (sequencer, servo, ...) joins each run over the bus.
    if cfg.episodes.count > 0 and set(actors) & HARDWARE:
        from robotap.demo_format import DemoFormatError
        from robotap.planning.build import PlanBuildError
        from robotap.sim.assets import MissingAssets
        from robotap.sim.evaluation.episodes import main_episodes

        try:
            return main_episodes(cfg, actors)
        except (StartupError, MissingAssets) as exc:
            print(f"robotap-runtime: could not start: {exc}", file=sys.stderr)
            return EXIT_START
        except (PlanBuildError, DemoFormatError) as exc:
            # The demos cannot make a plan: say which stage and why, not a traceback.
            print(f"robotap-runtime: could not build the plan: {exc}", file=sys.stderr)
            return EXIT_START
    run_dir = new_run_dir(cfg, args.config)
    write_atomic(run_dir / "config.json", effective_config_json(cfg))
    log_file = logging.FileHandler(run_dir / "run.log")
    log_file.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s"))
    logging.getLogger().addHandler(log_file)
    print(f"robotap-runtime: this run's files: {run_dir}/ (config.json, run.log, summary.json, "
          "the recording)", flush=True)
    try:
        report = asyncio.run(run(cfg, actors, run_dir=run_dir))
    except StartupError as exc:
        print(f"robotap-runtime: could not start: {exc}", file=sys.stderr)
        write_atomic(run_dir / "summary.json", json.dumps(
            {"started": False, "error": str(exc)}).encode() + b"\n")
        return EXIT_START
    finally:
        logging.getLogger().removeHandler(log_file)
        log_file.close()
    print_summary(report)
    write_atomic(run_dir / "summary.json", json.dumps({
        "started": True, "stop_reason": report.stop_reason, "seconds": round(report.seconds, 3),
        "failed": report.failed, "plan_outcome": report.plan_outcome,
        "plan_reason": report.plan_reason, "protective_stops": report.protective_stops,
        "restarts": report.restarts, "topics": report.topics}, indent=2).encode() + b"\n")
    return EXIT_FAILED if report.failed else EXIT_OK


if __name__ == "__main__":
    raise SystemExit(main())
