"""One process's run: open the bus, build the chosen actors, supervise them until the task ends,
a stop is asked for or the duration passes, and report. `robotap-runtime` (robotap/cli) is
the command line around it; the simulated episode runner calls it once per episode.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import msgspec

from robotap import messages as m
from robotap import topics
from robotap.actor_registry import HARDWARE, Resources, build_actor, open_resources
from robotap.actors.base import Actor, ActorContext, Select
from robotap.actors.supervisor import Supervisor
from robotap.bus import FakeBus
from robotap.bus.base import Bus
from robotap.clock import Clock, DrivenClock, MonotonicClock
from robotap.config import RuntimeConfig
from robotap.drivers.errors import DriverError
from robotap.drivers.hardware import open_hardware
from robotap.drivers.hardware_config import HardwareConfig


async def open_bus(cfg: RuntimeConfig) -> Bus:
    if cfg.bus.backend == "fake":
        return FakeBus(cfg.bus.namespace)
    from robotap.bus.zenoh_bus import ZenohBus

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
    # As the sequencer reported it; None: it reported no end (or no sequencer ran).
    plan_outcome: m.PlanOutcome | None = None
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


def new_run_dir(cfg: RuntimeConfig, config_path: str | Path, now: datetime | None = None
                ) -> Path:
    """`<runs_dir>/<config file stem>/<UTC timestamp>/`, created: one folder per run, never
    overwritten (a second run in the same second gets a `-2` suffix)."""
    stamp = (now or datetime.now(UTC)).strftime("%Y%m%dT%H%M%SZ")
    base = Path(cfg.runtime.runs_dir) / Path(config_path).stem
    for k in range(1, 1000):
        folder = base / (stamp if k == 1 else f"{stamp}-{k}")
        try:
            folder.mkdir(parents=True, exist_ok=False)
            return folder
        except FileExistsError:
            continue
    raise RuntimeError(f"cannot make a run folder under {base}")


def effective_config_json(cfg: RuntimeConfig) -> bytes:
    """The config as the run uses it (files, includes and --set merged, defaults filled)."""
    return msgspec.json.format(msgspec.json.encode(cfg), indent=2) + b"\n"


class StartupError(RuntimeError):
    """The run could not start: a bus, driver or model failed to open."""


async def run(cfg: RuntimeConfig, actor_names: list[str], resources: Resources | None = None,
              clock: Clock | None = None, stop_on_protective_stop: bool = False,
              run_dir: Path | None = None) -> RunReport:
    """run_dir: where this run's files go (`new_run_dir`); default `<runs_dir>/latest`."""
    async with contextlib.AsyncExitStack() as stack:
        try:
            devices = resources or open_resources(
                cfg, actor_names, run_dir or Path(cfg.runtime.runs_dir) / "latest")
            if (isinstance(cfg.devices, HardwareConfig) and resources is None
                    and set(actor_names) & HARDWARE):
                hw = await stack.enter_async_context(open_hardware(cfg.devices))
                devices.camera, devices.arm = hw.camera, hw.arm
                devices.gripper, devices.force_torque = hw.gripper, hw.ft
            for driver in devices.to_open:
                await stack.enter_async_context(driver)
        except (ValueError, RuntimeError, OSError, DriverError) as exc:
            raise StartupError(str(exc)) from exc
        return await _run(cfg, actor_names, devices, clock, stop_on_protective_stop)


async def _run(cfg: RuntimeConfig, actor_names: list[str], devices: Resources,
               clock: Clock | None, stop_on_protective_stop: bool) -> RunReport:
    # Simulated devices bring their own timeline (the physics time), which paces every actor.
    driven = devices.clock if isinstance(devices.clock, DrivenClock) else None
    clock = clock or devices.clock or MonotonicClock()
    try:
        bus = await open_bus(cfg)
    except RuntimeError as exc:
        raise StartupError(str(exc)) from exc
    t0 = time.monotonic()
    bus_log = None
    if cfg.runtime.bus_log:
        from robotap.runlog import RunLogWriter

        bus_log = RunLogWriter(devices.run_dir / "bus.log")
        bus.add_tap(lambda topic, msg: bus_log.write(topic.key, clock.now_ns(), bus.encode(msg)))
    try:
        ctx = ActorContext(bus, clock)
        devices.release_stop = devices.release_stop or asyncio.Event()
        actors: list[Actor] = [build_actor(name, ctx, cfg, devices) for name in actor_names]
        # A driven (simulated) timeline stops where the run's stop is requested: the end
        # state must not depend on how long the actors take to wind down.
        sup = Supervisor(bus, clock, actors, cfg.supervisor, finish_on=("sequencer", "recorder"),
                         on_stop_requested=driven.hold if driven is not None and clock is driven
                         else None)
        sup.install_signal_handlers(release_stop=devices.release_stop)
        seen: dict = {}
        background = [asyncio.create_task(status_printer(bus, sup, cfg.runtime.status_period_s, t0)),
                      asyncio.create_task(watch_outcome(bus, sup, seen, stop_on_protective_stop))]
        if driven is not None and clock is driven:
            background.append(asyncio.create_task(driven.run()))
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
            actors={a.name: a for a in actors}, plan_outcome=seen.get("plan_outcome"),
            plan_reason=seen.get("plan_reason", ""))
    finally:
        await bus.close()
        if bus_log is not None:
            bus_log.close()
