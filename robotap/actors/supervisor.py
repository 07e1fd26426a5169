"""The supervisor: it owns every actor of this process, one task each.

Each actor runs under a restart policy: a crash is logged and the actor restarted after a
backoff, up to `max_restarts` within `window_s`; past that budget the supervisor raises a
protective stop (the arm stops and stays stopped) and, by default, ends the run. Heartbeats
for each actor are published from here, but only for an actor whose own code is alive
(`robotap.liveness`: parked in a framework wait, or back from one since the last heartbeat),
so a crashed or hung actor goes silent for the arm watchdog and the monitor. SIGINT/SIGTERM end the run gracefully: every actor is
cancelled and its `on_stop()` runs (the arm actor commands zero velocity there).

The tasks are cancelled by hand, in the actors' order and then the helpers', rather than by
an `asyncio.TaskGroup`: a task group cancels in the order of a set of tasks, which changes
from run to run, and what the actors do as they stop (the arm's last zero command, the
sequencer's last status) must not, for a run to be reproducible. For the same reason a
simulated clock holds its time from the moment a stop is requested (`on_stop_requested`):
the actors' winding down takes wall time, not simulated time.
"""

from __future__ import annotations

import asyncio
import logging
import signal
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Literal

import msgspec

from robotap import messages as m
from robotap import topics
from robotap.actors.base import Actor
from robotap.bus.base import Bus
from robotap.clock import Clock
from robotap.liveness import attach

log = logging.getLogger("robotap.supervisor")


class RestartPolicy(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """The `[supervisor]` table."""

    max_restarts: Annotated[int, msgspec.Meta(ge=0)] = 3
    window_s: Annotated[float, msgspec.Meta(gt=0)] = 60.0
    backoff_s: Annotated[float, msgspec.Meta(ge=0)] = 0.2
    backoff_max_s: Annotated[float, msgspec.Meta(ge=0)] = 5.0
    # What happens when an actor exhausts its budget: a protective stop always; then either
    # end the whole run ("stop_run") or keep the other actors running ("keep_running").
    on_exhausted: Literal["stop_run", "keep_running"] = "stop_run"
    heartbeat_s: Annotated[float, msgspec.Meta(gt=0)] = 0.5


@dataclass
class ActorRecord:
    actor: Actor
    restarts: int = 0
    failures: list[str] = field(default_factory=list)
    state: m.ActorState = "starting"
    finished: bool = False
    beat_progress: int = -1  # the actor's progress at its last heartbeat
    hung_since_ns: int = -1  # when it was first seen neither waiting nor progressing


class Supervisor:
    def __init__(self, bus: Bus, clock: Clock, actors: list[Actor],
                 policy: RestartPolicy | None = None, finish_on: tuple[str, ...] = (),
                 on_stop_requested: Callable[[], None] | None = None) -> None:
        """finish_on: actors whose normal end ends the run (the sequencer: the plan is done).
        on_stop_requested: called once, at the moment the first stop is requested, before
        any actor is cancelled (the simulator's clock holds its time there)."""
        names = [a.name for a in actors]
        if len(set(names)) != len(names):
            raise ValueError(f"actor names must be unique, got {names}")
        self.bus = bus
        self.clock = clock
        self.policy = policy or RestartPolicy()
        self.records = {a.name: ActorRecord(a) for a in actors}
        self.finish_on = set(finish_on)
        self._stop = asyncio.Event()
        self._on_stop_requested = on_stop_requested
        self.stop_reason = ""
        self.protective_stops: list[str] = []

    def request_stop(self, reason: str = "requested") -> None:
        if not self._stop.is_set():
            self.stop_reason = reason
            self._stop.set()
            if self._on_stop_requested is not None:
                self._on_stop_requested()

    def install_signal_handlers(self, release_stop: asyncio.Event | None = None) -> None:
        """SIGINT/SIGTERM end the run; SIGUSR1 sets `release_stop` (the local operator's
        protective-stop release: only a user allowed to signal this process can send it)."""
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self.request_stop, f"signal {signal.Signals(sig).name}")
        if release_stop is not None:
            loop.add_signal_handler(signal.SIGUSR1, release_stop.set)

    def remove_signal_handlers(self) -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1):
            loop.remove_signal_handler(sig)

    def protective_stop(self, reason: str, source: str = "supervisor") -> None:
        self.protective_stops.append(reason)
        log.error("PROTECTIVE STOP: %s", reason)
        self.bus.publish(topics.PROTECTIVE_STOP, m.ProtectiveStop(
            stamp_ns=self.clock.now_ns(), source=source, engaged=True, reason=reason))

    async def _supervise(self, rec: ActorRecord) -> None:
        actor = rec.actor
        failure_times: list[int] = []
        backoff = self.policy.backoff_s
        attach(actor.liveness)  # this task is the actor's: its waits count as its liveness
        while True:
            rec.state = "running"
            try:
                await actor.run()
                rec.finished = True
                rec.state = "stopping"
                log.info("actor %s finished", actor.name)
                if actor.name in self.finish_on:
                    self.request_stop(f"{actor.name} finished")
                return
            except asyncio.CancelledError:
                rec.state = "stopping"
                raise
            except Exception as exc:
                now = self.clock.now_ns()
                reason = f"{type(exc).__name__}: {exc}"
                rec.failures.append(reason)
                log.exception("actor %s failed: %s", actor.name, reason)
                window_ns = int(self.policy.window_s * 1e9)
                failure_times = [t for t in failure_times if now - t <= window_ns] + [now]
                if len(failure_times) > self.policy.max_restarts:
                    rec.state = "failed"
                    self.protective_stop(
                        f"actor {actor.name} failed {len(failure_times)} times in "
                        f"{self.policy.window_s:g} s (last: {reason})")
                    if self.policy.on_exhausted == "stop_run":
                        self.request_stop(f"actor {actor.name} exhausted its restart budget")
                    return
                rec.restarts += 1
                self.bus.publish(topics.EVENTS, m.RunEvent(
                    stamp_ns=now, source="supervisor", kind="restart",
                    detail=f"{actor.name}: {reason}"))
                await self.clock.sleep_until(now + int(backoff * 1e9))
                backoff = min(max(backoff * 2, 1e-3), self.policy.backoff_max_s)
            finally:
                actor.release_subscriptions()
                try:
                    await actor.on_stop()
                except Exception:
                    log.exception("actor %s: on_stop failed", actor.name)

    async def _heartbeats(self) -> None:
        period_ns = int(self.policy.heartbeat_s * 1e9)
        seq = 0
        deadline = self.clock.now_ns()
        while True:
            now = self.clock.now_ns()
            for rec in self.records.values():
                if rec.state in ("running", "starting") and self._alive(rec, now):
                    self.bus.publish(topics.HEARTBEAT, rec.actor.heartbeat(seq, rec.state, period_ns))
            seq += 1
            deadline += period_ns
            await self.clock.sleep_until(deadline)

    def _alive(self, rec: ActorRecord, now_ns: int) -> bool:
        """Whether `rec`'s actor is parked in a framework wait or came back from one since
        its last heartbeat; a first heartbeat is always sent (the actor is starting)."""
        live = rec.actor.liveness
        alive = live.waiting > 0 or live.progress != rec.beat_progress
        rec.beat_progress = live.progress
        if alive:
            if rec.hung_since_ns >= 0:
                log.warning("actor %s is responsive again after %.2f s", rec.actor.name,
                            (now_ns - rec.hung_since_ns) / 1e9)
            rec.hung_since_ns = -1
        elif rec.hung_since_ns < 0:
            rec.hung_since_ns = now_ns
            log.warning("actor %s is busy outside the framework's waits (no heartbeat)",
                        rec.actor.name)
        return alive

    async def run(self, duration_s: float | None = None) -> str:
        """Run every actor until all finish, a stop is requested, or `duration_s` passes.
        Returns the stop reason."""
        tasks = [asyncio.create_task(self._supervise(r), name=f"actor:{n}")
                 for n, r in self.records.items()]
        helpers = [asyncio.create_task(self._heartbeats(), name="heartbeats")]
        if duration_s is not None:
            async def deadline() -> None:
                await self.clock.sleep_until(self.clock.now_ns() + int(duration_s * 1e9))
                self.request_stop(f"duration {duration_s:g} s reached")
            helpers.append(asyncio.create_task(deadline(), name="deadline"))

        async def all_done() -> None:
            await asyncio.gather(*tasks, return_exceptions=True)
            self.request_stop(self.stop_reason or "all actors finished")

        helpers.append(asyncio.create_task(all_done(), name="all-done"))
        try:
            await self._stop.wait()
        finally:
            for t in tasks + helpers:
                t.cancel()
            await asyncio.gather(*tasks, *helpers, return_exceptions=True)
        return self.stop_reason

    def restarts(self) -> dict[str, int]:
        return {n: r.restarts for n, r in self.records.items()}
