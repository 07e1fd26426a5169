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
import contextlib
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from robotap import topics
from robotap.actors.base import Actor, ActorContext, Select
from robotap.actors.registry import ACTORS, HARDWARE, Resources, build_actor, open_resources
from robotap.actors.supervisor import Supervisor
from robotap.bus import FakeBus, ZenohBus
from robotap.bus.base import Bus
from robotap.clock import Clock, MonotonicClock
from robotap.config import RuntimeConfig
from robotap.config_loader import ConfigError, load_config
from robotap.drivers.errors import DriverError
from robotap.drivers.hardware_config import HardwareConfig, open_hardware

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


async def open_bus(cfg: RuntimeConfig) -> Bus:
    if cfg.bus.backend == "fake":
        return FakeBus(cfg.bus.namespace)
    return await ZenohBus.open(cfg.bus)


@dataclass
class RunReport:
    stop_reason: str
    seconds: float
    topics: dict[str, dict[str, int]]
    restarts: dict[str, int]
    protective_stops: list[str] = field(default_factory=list)
    failed: bool = False
    # The actor objects, for the episode runner to read outcomes and figures off.
    actors: dict[str, Actor] = field(default_factory=dict)
    plan_outcome: str = ""  # "succeeded" / "failed" as the sequencer reported it, "" if none
    plan_reason: str = ""


def status_line(bus: Bus, sup: Supervisor, t0: float) -> str:
    stats = bus.stats()
    parts = [f"{k} {s.published}/{s.received}" for k, s in sorted(stats.items())]
    drops = sum(s.dropped for s in stats.values())  # queue overflows; superseded is by design
    errors = sum(s.decode_errors for s in stats.values())
    restarts = sum(sup.restarts().values())
    return (f"[{time.monotonic() - t0:7.1f} s] pub/rx: {' | '.join(parts) or '-'} | "
            f"drops {drops} | decode errors {errors} | restarts {restarts}")


async def watch_outcome(bus: Bus, sup: Supervisor, report: dict, stop_on_protective_stop: bool
                        ) -> None:
    """End the run when the plan reports its outcome (from any process), and, if asked, at
    the first protective stop; `report` gets what was seen."""
    statuses = bus.subscribe(topics.STAGE_STATUS)
    stops = bus.subscribe(topics.PROTECTIVE_STOP)
    sel = Select(sup.clock, status=statuses, stop=stops)
    try:
        while True:
            got = await sel.wait()
            st = got.get("status")
            if st is not None and st.outcome in ("succeeded", "failed"):
                report["plan_outcome"], report["plan_reason"] = st.outcome, st.reason
                sup.request_stop(f"plan {st.outcome}: {st.reason}")
            stop = got.get("stop")
            if stop is not None and stop.engaged:
                report.setdefault("protective_stops", []).append(f"{stop.source}: {stop.reason}")
                if stop_on_protective_stop:
                    sup.request_stop(f"protective stop: {stop.reason}")
    finally:
        sel.close()


async def status_printer(bus: Bus, sup: Supervisor, period_s: float, t0: float) -> None:
    while True:
        await asyncio.sleep(period_s)
        print(status_line(bus, sup, t0), flush=True)


class StartupError(RuntimeError):
    """The run could not start: a bus, driver or model failed to open."""


async def run(cfg: RuntimeConfig, actor_names: list[str], resources: Resources | None = None,
              clock: Clock | None = None, stop_on_protective_stop: bool = False) -> RunReport:
    async with contextlib.AsyncExitStack() as stack:
        try:
            devices = resources or open_resources(cfg, actor_names,
                                                  Path(cfg.runtime.runs_dir) / "latest")
            if (isinstance(cfg.devices, HardwareConfig) and resources is None
                    and set(actor_names) & HARDWARE):
                hw = await stack.enter_async_context(open_hardware(cfg.devices))
                devices.camera, devices.arm = hw.camera, hw.arm
                devices.gripper, devices.force_torque = hw.gripper, hw.ft
        except (ValueError, RuntimeError, OSError, DriverError) as exc:
            raise StartupError(str(exc)) from exc
        return await _run(cfg, actor_names, devices, clock, stop_on_protective_stop)


async def _run(cfg: RuntimeConfig, actor_names: list[str], devices: Resources,
               clock: Clock | None, stop_on_protective_stop: bool) -> RunReport:
    # In simulation time is the physics time: the world's clock paces every actor.
    sim_clock = devices.world.clock if devices.world is not None else None
    clock = clock or sim_clock or MonotonicClock()
    try:
        bus = await open_bus(cfg)
    except RuntimeError as exc:
        raise StartupError(str(exc)) from exc
    t0 = time.monotonic()
    try:
        ctx = ActorContext(bus, clock)
        devices.release_stop = devices.release_stop or asyncio.Event()
        actors: list[Actor] = [build_actor(name, ctx, cfg, devices) for name in actor_names]
        sup = Supervisor(bus, clock, actors, cfg.supervisor, finish_on=("sequencer",))
        sup.install_signal_handlers(release_stop=devices.release_stop)
        seen: dict = {}
        background = [asyncio.create_task(status_printer(bus, sup, cfg.runtime.status_period_s, t0)),
                      asyncio.create_task(watch_outcome(bus, sup, seen, stop_on_protective_stop))]
        if sim_clock is not None and clock is sim_clock:
            background.append(asyncio.create_task(sim_clock.run()))
        try:
            reason = await sup.run(cfg.runtime.duration_s)
        finally:
            for task in background:
                task.cancel()
            await asyncio.gather(*background, return_exceptions=True)
            sup.remove_signal_handlers()
        stops = list(dict.fromkeys(  # the supervisor's own stops are also seen on the bus
            [f"supervisor: {r}" for r in sup.protective_stops] + seen.get("protective_stops", [])))
        failed = bool(stops) or any(r.state == "failed" for r in sup.records.values())
        failed = failed or seen.get("plan_outcome") == "failed"
        return RunReport(
            stop_reason=reason, seconds=time.monotonic() - t0,
            topics={k: vars(s).copy() for k, s in bus.stats().items()},
            restarts=sup.restarts(), protective_stops=stops, failed=failed,
            actors={a.name: a for a in actors}, plan_outcome=seen.get("plan_outcome", ""),
            plan_reason=seen.get("plan_reason", ""))
    finally:
        await bus.close()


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
    sys.setswitchinterval(cfg.runtime.gil_switch_interval_s)
    logging.basicConfig(level=cfg.runtime.log_level.upper(),
                        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")
    if not actors:
        print("robotap-runtime: no actors to run", file=sys.stderr)
        return EXIT_CONFIG
    print(f"robotap-runtime: actors {', '.join(actors)}; bus {cfg.bus.backend} "
          f"mode={cfg.bus.mode} listen={cfg.bus.listen} connect={cfg.bus.connect} "
          f"namespace={cfg.bus.namespace}", flush=True)
    if "arm" in actors:
        print(f"robotap-runtime: release a protective stop from this host with "
              f"`kill -USR1 {os.getpid()}`", flush=True)
    # Episodes are run by the process that owns the simulated world; a process with only
    # "brain" actors (sequencer, servo, ...) joins each run over the bus.
    if cfg.episodes.count > 0 and set(actors) & HARDWARE:
        from robotap.demo_format import DemoFormatError
        from robotap.episodes import main_episodes
        from robotap.planning.build import PlanBuildError

        try:
            return main_episodes(cfg, actors)
        except StartupError as exc:
            print(f"robotap-runtime: could not start: {exc}", file=sys.stderr)
            return EXIT_START
        except (PlanBuildError, DemoFormatError) as exc:
            # The demos cannot make a plan: say which stage and why, not a traceback.
            print(f"robotap-runtime: could not build the plan: {exc}", file=sys.stderr)
            return EXIT_START
    try:
        report = asyncio.run(run(cfg, actors))
    except StartupError as exc:
        print(f"robotap-runtime: could not start: {exc}", file=sys.stderr)
        return EXIT_START
    print_summary(report)
    return EXIT_FAILED if report.failed else EXIT_OK


if __name__ == "__main__":
    raise SystemExit(main())
