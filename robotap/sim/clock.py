"""A clock whose time is the physics time, so a run is deterministic and as fast as the CPU.

`SimClock` implements `robotap.clock.Clock`. Sleepers register a deadline; `run()` (one task in
the runtime's task group) repeatedly lets every ready task run, then steps the physics to the
earliest deadline and wakes that sleeper. Nothing ever waits on the wall clock.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import time

from robotap.sim.physics import Physics


class SimClock:
    """`now_ns()` = physics time (+ `offset_ns`); `sleep_until` waits until the physics is
    stepped past the deadline by `run()` or `advance_to()`."""

    def __init__(self, physics: Physics, offset_ns: int = 0) -> None:
        self.physics = physics
        self.offset_ns = offset_ns
        # Real-time pacing (`pace_realtime`): sim time never runs ahead of the wall clock, so
        # processes on the wall clock (a tracker elsewhere) see consistent timestamps.
        self.realtime = False
        self._sleepers: list[tuple[int, int, asyncio.Future[None]]] = []
        self._order = itertools.count()
        self._held = False

    def pace_realtime(self) -> None:
        """From now on run no faster than real time, with `now_ns()` on the system monotonic
        clock (`time.monotonic_ns`) that other processes stamp their messages with."""
        self.offset_ns = time.monotonic_ns() - self.physics.time_ns
        self.realtime = True

    def catch_up_with_wall(self) -> None:
        """Under real-time pacing, move `now_ns()` forward to the wall clock if it fell behind
        while nobody drove time (between two runs: a plan being built, a demo being written).
        Without this the next run would step physics flat out until it caught up, and actors
        on the wall clock (the tracker's latency) would see the world in fast-forward. Never
        moves time backwards."""
        self.offset_ns = max(self.offset_ns, time.monotonic_ns() - self.physics.time_ns)

    def now_ns(self) -> int:
        return self.physics.time_ns + self.offset_ns

    async def sleep_until(self, t_ns: int) -> None:
        if t_ns <= self.now_ns():
            await asyncio.sleep(0)
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        heapq.heappush(self._sleepers, (t_ns, next(self._order), fut))
        await fut

    def hold(self) -> None:
        """Stop time where it is: `run()` steps no more physics and wakes no more sleepers
        (until the next `run()`). The runtime calls this the moment a run's stop is
        requested: what follows is bookkeeping (actors' `on_stop`, a recording flushed by
        its thread), and physics stepped meanwhile for another sleeper (press_slide's
        scoring observer) made the end state depend on how long that took in wall time.
        `advance_to` still steps (the episode's settling, with the arm stopped)."""
        self._held = True

    def advance_to(self, t_ns: int) -> None:
        """Step physics (synchronously) until `now_ns() >= t_ns`; wakes nobody."""
        self.physics.step_until(t_ns - self.offset_ns)

    async def _drain(self) -> None:
        """Let every woken task run to its next await before physics moves on: a chain of
        wake-ups (frame -> tracker -> servo -> arm) stepped over by 9 ms of physics midway is
        latency the robot would not have. Done when the loop's ready queue is empty (CPython's
        event loops keep it in `_ready`); elsewhere a fixed number of passes."""
        ready = getattr(asyncio.get_running_loop(), "_ready", None)
        for i in range(1000 if ready is not None else 20):
            await asyncio.sleep(0)
            if ready is not None and i >= 1 and not ready:
                return

    async def run(self, until_ns: int | None = None) -> None:
        """Drive time: wake sleepers in deadline order, stepping physics in between. Returns at
        `until_ns` (or runs until cancelled). Physics with no sleeper waiting stops moving."""
        if self.realtime:
            self.catch_up_with_wall()
        self._held = False
        while True:
            await self._drain()
            if self._held:
                if until_ns is not None:
                    return
                await asyncio.sleep(0.0005)  # the run is ending: wait to be cancelled
                continue
            self._sleepers = [s for s in self._sleepers if not s[2].done()]
            heapq.heapify(self._sleepers)
            if not self._sleepers:
                if until_ns is not None and self.now_ns() < until_ns:
                    self.advance_to(until_ns)
                if until_ns is not None:
                    return
                # Nobody is waiting on sim time (actors blocked on I/O): yield without spinning.
                await asyncio.sleep(0.0005)
                continue
            t, _, fut = heapq.heappop(self._sleepers)
            if until_ns is not None and t > until_ns:
                heapq.heappush(self._sleepers, (t, next(self._order), fut))
                self.advance_to(until_ns)
                return
            if self.realtime:
                ahead = (t - time.monotonic_ns()) / 1e9
                if ahead > 0:
                    # Wait in short slices: a task busy just now may still register an
                    # earlier deadline, which must not wait for this one.
                    heapq.heappush(self._sleepers, (t, next(self._order), fut))
                    await asyncio.sleep(min(ahead, 0.002))
                    continue
            self.advance_to(t)
            fut.set_result(None)
