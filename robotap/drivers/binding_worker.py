"""One worker thread for a robot binding's blocking calls (shared by the Franka and UR arms).

The event loop never runs binding code: `call(fn, what)` runs `fn` on the worker and
awaits it at most `timeout_s`; a binding call that does not return in time is reported as
`ArmFault(kind="connection")` while the loop keeps running. Calls run one at a time, in the
order made, so a stop can never overtake the command before it.

`inline=True` is for a simulated binding (`drivers/sim/franka_backend.py`): its calls are the
simulator's own and must run on the loop, between physics steps, so a run stays the same run
for run; they cannot hang, so there is no timeout. Exceptions come back the same way.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
from collections.abc import Callable
from typing import TypeVar

from robotap.deadlines import within
from robotap.drivers.errors import ArmFault

T = TypeVar("T")


class BindingFailure:
    """An exception raised by the binding, carried back from the worker."""

    def __init__(self, error: BaseException) -> None:
        self.error = error


class BindingWorker:
    def __init__(self, device: str, timeout_s: float, name: str, inline: bool = False) -> None:
        self.device = device
        self.timeout_s = timeout_s
        self.name = name
        self.inline = inline
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._inline_running = False

    @property
    def running(self) -> bool:
        return self._executor is not None or self._inline_running

    def start(self) -> None:
        if self.inline:
            self._inline_running = True
            return
        if self._executor is None:
            self._executor = concurrent.futures.ThreadPoolExecutor(
                max_workers=1, thread_name_prefix=self.name)

    async def call(self, fn: Callable[[], T], what: str) -> T | BindingFailure:
        """`fn()`'s result, or a `BindingFailure` with what it raised. Raises `ArmFault`
        itself when not started or when `fn` overruns `timeout_s`."""
        if self.inline and self._inline_running:
            return _capture(fn)()
        if self._executor is None:
            raise ArmFault(self.device, f"{what}: not connected (call connect() first)",
                           "connection")
        fut = asyncio.get_running_loop().run_in_executor(self._executor, _capture(fn))
        try:
            return await within(fut, self.timeout_s)
        except TimeoutError:
            raise ArmFault(self.device, f"{what}: the binding did not return within "
                           f"{self.timeout_s:g} s", "connection", False) from None

    async def close(self, last: Callable[[], object] | None = None) -> None:
        """Run `last` (e.g. the binding's disconnect) on the worker, then stop it."""
        if self.inline:
            was, self._inline_running = self._inline_running, False
            if was and last is not None:
                _capture(last)()
            return
        executor, self._executor = self._executor, None
        if executor is None:
            return
        try:
            if last is not None:
                fut = asyncio.get_running_loop().run_in_executor(executor, _capture(last))
                await within(fut, self.timeout_s)
        except TimeoutError:
            pass
        finally:
            executor.shutdown(wait=False)


def _capture(fn: Callable[[], T]) -> Callable[[], T | BindingFailure]:
    def run() -> T | BindingFailure:
        try:
            return fn()
        except Exception as e:  # crosses the thread boundary, mapped on the loop
            return BindingFailure(e)
    return run
