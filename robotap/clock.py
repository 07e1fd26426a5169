"""Clocks that pace actors. Tests and the simulator replace the wall clock.

All times are integer nanoseconds on a monotonic timeline (never wall-clock time).
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import time
from typing import Protocol, runtime_checkable


class Clock(Protocol):
    def now_ns(self) -> int:
        """Current monotonic time in ns."""
        ...

    async def sleep_until(self, t_ns: int) -> None:
        """Return once `now_ns() >= t_ns`."""
        ...


@runtime_checkable
class DrivenClock(Clock, Protocol):
    """A timeline that moves only while `run()` drives it (a simulator's physics): the process
    that owns it runs `run()` beside its actors."""

    async def run(self) -> None:
        ...

    def hold(self) -> None:
        """Stop the timeline where it is (a run's stop was requested); `run()` moves it no
        more until it is run again."""
        ...


class MonotonicClock:
    """The real clock: `time.monotonic_ns` and asyncio sleeps."""

    def now_ns(self) -> int:
        return time.monotonic_ns()

    async def sleep_until(self, t_ns: int) -> None:
        delay = (t_ns - time.monotonic_ns()) / 1e9
        if delay > 0:
            await asyncio.sleep(delay)


class FakeClock:
    """A clock that moves only when told to (`advance`), so periodic actors run in tests
    deterministically and instantly. Sleepers wake in deadline order."""

    def __init__(self, start_ns: int = 0) -> None:
        self._now = start_ns
        self._sleepers: list[tuple[int, int, asyncio.Future[None]]] = []
        self._order = itertools.count()

    def now_ns(self) -> int:
        return self._now

    async def sleep_until(self, t_ns: int) -> None:
        if t_ns <= self._now:
            await asyncio.sleep(0)
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        heapq.heappush(self._sleepers, (t_ns, next(self._order), fut))
        await fut

    async def advance(self, dt_ns: int) -> None:
        """Move time forward by `dt_ns`, waking each sleeper at its deadline in turn and letting
        the woken tasks run before time moves on."""
        target = self._now + dt_ns
        await _let_tasks_run()  # tasks created just before register their sleeps first
        while self._sleepers and self._sleepers[0][0] <= target:
            t, _, fut = heapq.heappop(self._sleepers)
            self._now = max(self._now, t)
            if not fut.done():
                fut.set_result(None)
            await _let_tasks_run()
        self._now = target
        await _let_tasks_run()


async def _let_tasks_run(rounds: int = 20) -> None:
    """Give ready tasks a few loop iterations to reach their next await."""
    for _ in range(rounds):
        await asyncio.sleep(0)
