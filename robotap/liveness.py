"""How a process tells a live actor from a hung one, without trusting the actor's word.

An actor is alive while its own code keeps coming back to the framework: it is parked in one
of the framework's waits (an inbox, a `Select`, a tick) or has come back from one since the
last look. An actor stuck anywhere else (a driver call that never returns, a deadlock, a
compute loop) is neither, and its heartbeats stop (`Supervisor`), so the arm's watchdog sees
it silent and latches a protective stop.

The supervisor gives each actor's task its own `Liveness` through a context variable (each
asyncio task has its own context, so actors never see each other's); code outside a
supervised actor finds none and is not counted.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from contextvars import ContextVar
from dataclasses import dataclass


@dataclass
class Liveness:
    """progress: times the actor came back from a framework wait (a counter that only grows;
    heartbeats carry it); waiting: > 0 while the actor is parked in one."""

    progress: int = 0
    waiting: int = 0


_current: ContextVar[Liveness | None] = ContextVar("robotap_actor_liveness", default=None)


def attach(live: Liveness) -> None:
    """Make `live` the current task's record (the supervisor, in the actor's own task)."""
    _current.set(live)


@contextlib.contextmanager
def parked() -> Iterator[None]:
    """Around a framework wait: the actor is idle by design, not hung."""
    live = _current.get()
    if live is None:
        yield
        return
    live.waiting += 1
    try:
        yield
    finally:
        live.waiting -= 1
        live.progress += 1
