"""The actor base: declared inputs and outputs, a `run()` coroutine, paced ticks, heartbeats.

An actor is wiring: it subscribes to its inputs, calls algorithms, publishes its outputs.
It may publish only on topics it declares in `outputs` and subscribe only to `inputs`, so the
class header is the actor's line in the dataflow diagram.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

from robotap import messages as m
from robotap import topics
from robotap.bus.base import Bus, Subscription
from robotap.clock import Clock
from robotap.liveness import Liveness, parked
from robotap.topics import Topic

T = TypeVar("T")


@dataclass
class ActorContext:
    """What every actor gets: the bus, the clock, its logger."""

    bus: Bus
    clock: Clock
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("robotap.actor"))


@dataclass
class TickStats:
    ticks: int = 0
    overruns: int = 0  # ticks that started more than one period late (skipped ahead)


class Actor:
    """Subclass, set `inputs`/`outputs`, implement `run()`.

    `run()` returning means the actor is done; raising means it failed (the supervisor
    decides whether to restart it). `on_stop()` runs on every exit path, including
    cancellation, so an actor that owns hardware puts it in a safe state there.
    """

    inputs: ClassVar[tuple[Topic[Any], ...]] = ()
    outputs: ClassVar[tuple[Topic[Any], ...]] = ()

    def __init__(self, name: str, ctx: ActorContext) -> None:
        self.name = name
        self.ctx = ctx
        self.bus = ctx.bus
        self.clock = ctx.clock
        self.log = logging.getLogger(f"robotap.actor.{name}")
        self.tick_stats = TickStats()
        self.liveness = Liveness()
        self._subs: list[Subscription[Any]] = []

    async def run(self) -> None:
        raise NotImplementedError

    async def on_stop(self) -> None:
        """Called once after `run()` ends for any reason."""

    def subscribe(self, topic: Topic[T]) -> Subscription[T]:
        if topic not in self.inputs and topic is not topics.PROTECTIVE_STOP:
            raise ValueError(f"actor {self.name}: {topic.key} is not among its declared inputs")
        sub = self.bus.subscribe(topic)
        self._subs.append(sub)
        return sub

    def publish(self, topic: Topic[T], msg: T) -> None:
        if topic not in self.outputs and topic not in _ALWAYS_ALLOWED:
            raise ValueError(f"actor {self.name}: {topic.key} is not among its declared outputs")
        self.bus.publish(topic, msg)

    def now_ns(self) -> int:
        return self.clock.now_ns()

    async def ticks(self, period_ns: int) -> AsyncIterator[int]:
        """Yield tick indices every `period_ns` on the actor's clock, drift-free.

        A tick that starts more than a period late is counted as an overrun and the schedule
        skips ahead instead of bursting to catch up (a burst of stale control ticks is worse
        than a missed one).
        """
        if period_ns <= 0:
            raise ValueError(f"actor {self.name}: tick period must be > 0 ns, got {period_ns}")
        deadline = self.clock.now_ns()
        index = 0
        while True:
            deadline += period_ns
            with parked():
                await self.clock.sleep_until(deadline)
            late = self.clock.now_ns() - deadline
            if late >= period_ns:
                self.tick_stats.overruns += 1
                deadline += (late // period_ns) * period_ns
            self.tick_stats.ticks += 1
            yield index
            index += 1

    def release_subscriptions(self) -> None:
        """Close this actor's subscriptions (the supervisor, when its run ends; a restart
        subscribes anew)."""
        for sub in self._subs:
            self.bus.unsubscribe(sub)
        self._subs.clear()

    def heartbeat(self, seq: int, state: m.ActorState, period_ns: int) -> m.Heartbeat:
        return m.Heartbeat(stamp_ns=self.now_ns(), source=self.name, actor=self.name, seq=seq,
                           state=state, period_ns=period_ns, progress=self.liveness.progress)


class Select:
    """Wait on several subscriptions and a deadline at once.

    `await sel.wait(deadline_ns)` returns {name: message} for the inboxes that delivered (empty
    when the deadline passed first). Pending receives carry over to the next call, so nothing
    is lost between calls. `close()` cancels them.
    """

    def __init__(self, clock: Clock, **subs: Subscription[Any]) -> None:
        self.clock = clock
        self.subs = subs
        self._pending: dict[str, asyncio.Task[Any]] = {}

    async def wait(self, deadline_ns: int | None = None) -> dict[str, Any]:
        for name, sub in self.subs.items():
            if name not in self._pending:
                self._pending[name] = asyncio.create_task(sub.recv())
        waiters: set[asyncio.Task[Any]] = set(self._pending.values())
        sleeper = None
        if deadline_ns is not None:
            sleeper = asyncio.create_task(self.clock.sleep_until(deadline_ns))
            waiters.add(sleeper)
        try:
            with parked():
                done, _ = await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
        finally:
            if sleeper is not None:
                sleeper.cancel()
        got = {}
        for name, task in list(self._pending.items()):
            if task in done:
                del self._pending[name]
                got[name] = task.result()
        return got

    def close(self) -> None:
        for task in self._pending.values():
            task.cancel()
        self._pending.clear()


# Every actor may report health and raise a protective stop.
_ALWAYS_ALLOWED = (topics.HEARTBEAT, topics.PROTECTIVE_STOP, topics.EVENTS)
