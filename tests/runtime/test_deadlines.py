"""`robotap.deadlines.within`: a deadline that never loses the caller's cancellation, where
Python 3.11's `asyncio.wait_for` does (the taught cell's shutdown hang, session 25)."""

from __future__ import annotations

import asyncio
import re
from pathlib import Path

import pytest

from robotap.deadlines import within
from robotap.drivers.robotiq.modbus import ModbusRtuLink

REPO = Path(__file__).resolve().parents[2]


async def _cancel_as_it_completes(waiting) -> object:
    """Run `waiting(fut)` in a task; complete `fut` and cancel the task in one loop
    iteration; return what the task returned, or "cancelled"."""
    fut = asyncio.get_running_loop().create_future()
    task = asyncio.create_task(waiting(fut))
    for _ in range(3):
        await asyncio.sleep(0)
    fut.set_result("result")
    task.cancel()
    try:
        return await task
    except asyncio.CancelledError:
        return "cancelled"


async def test_a_cancellation_that_arrives_as_the_future_completes_is_kept():
    assert await _cancel_as_it_completes(lambda fut: within(fut, 10.0)) == "cancelled"


async def test_the_deadline_raises_timeout_and_cancels_what_it_waited_on():
    fut = asyncio.get_running_loop().create_future()
    with pytest.raises(TimeoutError):
        await within(fut, 0.01)
    assert fut.cancelled()
    assert await within(asyncio.sleep(0, "done"), 1.0) == "done"


async def test_a_modbus_transaction_cancelled_as_its_answer_arrives_stays_cancelled(monkeypatch):
    # The gripper actor's 10 Hz status read, cancelled by the supervisor at the end of a run
    # in the iteration its executor thread answers: the actor must not carry on.
    link = ModbusRtuLink("/dev/null", baudrate=115200, device_id=9, timeout_s=1.0, retries=0,
                         name="test")
    link._executor = object()  # connected, as far as a transaction checks
    loop = asyncio.get_running_loop()

    async def transaction(fut):
        monkeypatch.setattr(loop, "run_in_executor", lambda executor, fn: fut)
        return await link._run(lambda: None, "read 1 at 0")

    assert await _cancel_as_it_completes(transaction) == "cancelled"


def test_no_asyncio_wait_for_in_the_package():
    """Every deadline in robotap goes through `within` (a new `asyncio.wait_for` would bring
    the lost cancellation back on Python 3.11)."""
    hits = [f"{p.relative_to(REPO)}:{i}" for p in sorted((REPO / "robotap").rglob("*.py"))
            for i, line in enumerate(p.read_text().splitlines(), 1)
            if re.search(r"\basyncio\.wait_for\(", line)]
    assert hits == []
