"""Every hardware-driver test runs under a hard deadline: a driver that hangs fails the test
instead of stalling the suite."""

from __future__ import annotations

import signal
from collections.abc import Iterator

import pytest

TEST_DEADLINE_S = 15.0


@pytest.fixture(autouse=True)
def deadline() -> Iterator[None]:
    def expire(signum: int, frame: object) -> None:
        raise TimeoutError(f"test exceeded its {TEST_DEADLINE_S} s deadline (a driver hung?)")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, TEST_DEADLINE_S)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
