"""Awaiting with a deadline, without losing a cancellation.

Python 3.11's `asyncio.wait_for` returns the result when the awaited future completes in the
same loop iteration as the task's cancellation, and the cancellation is lost (CPython
gh-86296, fixed in 3.12). A driver call inside an actor then carries on after the
supervisor has cancelled it, and an actor waiting on a held sim clock never ends: the
runtime's shutdown waits for it forever. This was session 25's hang of the taught cell, whose
gripper actor polls the 2F-85 over Modbus ten times a second. `asyncio.timeout` keeps the
cancellation.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable
from typing import TypeVar

T = TypeVar("T")


async def within(awaitable: Awaitable[T], timeout_s: float) -> T:
    """`await awaitable`, raising TimeoutError after `timeout_s` seconds (the awaitable is
    then cancelled); a cancellation of the caller always propagates."""
    async with asyncio.timeout(timeout_s):
        return await awaitable
