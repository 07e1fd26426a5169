"""Tasks: each adds objects to the world, resets them by seed, tests success and scores.

`make_task(name)` builds one by name; `TASKS` lists them."""

from __future__ import annotations

from robotap.sim.tasks.base import Task
from robotap.sim.tasks.insert import Insert
from robotap.sim.tasks.pick_place import PickPlace
from robotap.sim.tasks.press_slide import PressSlide
from robotap.sim.tasks.stack import Stack

TASKS: dict[str, type[Task]] = {
    "pick_place": PickPlace,
    "stack": Stack,
    "insert": Insert,
    "press_slide": PressSlide,
}


def make_task(name: str) -> Task:
    try:
        return TASKS[name]()
    except KeyError:
        raise ValueError(f"unknown sim task {name!r}; known: {sorted(TASKS)}") from None


__all__ = ["TASKS", "Task", "make_task", "Insert", "PickPlace", "PressSlide", "Stack"]
