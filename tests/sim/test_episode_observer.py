"""Tasks scored along the way (press_slide) observe every control period of a runtime
episode, on the simulated clock, as under the scripted demonstrator. Before, only the
demonstrator called `Task.observe`, so press_slide could not succeed under the runtime."""

from __future__ import annotations

import asyncio

from robotap.sim.evaluation import episodes
from robotap.sim.tasks.base import Task
from robotap.sim.tasks.press_slide import PressSlide


class _Clock:
    """Simulated time that moves to whatever deadline is awaited."""

    def __init__(self) -> None:
        self.t = 1_000

    def now_ns(self) -> int:
        return self.t

    async def sleep_until(self, t_ns: int) -> None:
        self.t = max(self.t, t_ns)
        await asyncio.sleep(0)


class _Task:
    def __init__(self) -> None:
        self.seen: list[int] = []


class _World:
    def __init__(self) -> None:
        self.clock = _Clock()
        self.physics = object()
        self.task = _Task()
        self.task.observe = lambda physics: self.task.seen.append(self.clock.t)


def test_observer_calls_observe_each_period_until_cancelled():
    world = _World()

    async def main():
        job = asyncio.create_task(episodes._observe_task(world, 100_000_000))
        for _ in range(20):
            await asyncio.sleep(0)
        job.cancel()
        n = len(world.task.seen)
        for _ in range(5):
            await asyncio.sleep(0)
        assert len(world.task.seen) == n  # nothing after the cancel
        return n

    n = asyncio.run(main())
    assert n >= 3
    assert world.task.seen == [1_000 + 100_000_000 * k for k in range(1, n + 1)]


def test_only_tasks_that_observe_get_an_observer():
    assert PressSlide.observe is not Task.observe
    from robotap.sim.tasks.pick_place import PickPlace
    assert PickPlace.observe is Task.observe
