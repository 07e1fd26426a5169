"""`BindingWorker`: a real binding's calls on one worker thread, a simulated one's on the loop."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from robotap.drivers.binding_worker import BindingFailure, BindingWorker
from robotap.drivers.errors import ArmFault


async def test_calls_run_on_the_worker_thread_in_order_and_carry_exceptions_back():
    worker = BindingWorker("arm", 1.0, "arm-binding")
    worker.start()
    try:
        order = []
        ids = await asyncio.gather(*(worker.call(lambda i=i: (order.append(i),
                                                              threading.get_ident())[1], "c")
                                     for i in range(5)))
        assert order == [0, 1, 2, 3, 4] and len(set(ids)) == 1
        assert ids[0] != threading.get_ident()
        failed = await worker.call(lambda: 1 / 0, "divide")
        assert isinstance(failed, BindingFailure) and isinstance(failed.error, ZeroDivisionError)
    finally:
        await worker.close()


async def test_a_hung_binding_call_is_a_connection_fault_and_the_loop_keeps_running():
    worker = BindingWorker("arm", 0.05, "arm-binding")
    worker.start()
    try:
        with pytest.raises(ArmFault, match="did not return within 0.05 s") as fault:
            await worker.call(lambda: time.sleep(0.5), "hang")
        assert fault.value.kind == "connection"
    finally:
        await worker.close()


async def test_inline_calls_run_on_the_loop_and_carry_exceptions_back():
    worker = BindingWorker("sim arm", 1.0, "unused", inline=True)
    with pytest.raises(ArmFault, match="not connected"):
        await worker.call(lambda: 1, "early")
    worker.start()
    assert worker.running
    assert await worker.call(threading.get_ident, "where") == threading.get_ident()
    failed = await worker.call(lambda: 1 / 0, "divide")
    assert isinstance(failed, BindingFailure) and isinstance(failed.error, ZeroDivisionError)
    closed = []
    await worker.close(lambda: closed.append(True))
    assert closed == [True] and not worker.running
    with pytest.raises(ArmFault, match="not connected"):
        await worker.call(lambda: 1, "late")
