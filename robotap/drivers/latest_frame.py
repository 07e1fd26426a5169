"""Latest-frame hand-over from a capture thread to asyncio readers.

The capture thread `publish()`es every frame; `next_after(seq)` returns the newest frame
newer than `seq`, waiting for one if needed, and raises `CameraStalled` when none comes
within the timeout (or at once when the source has `finish()`ed with a reason). Frames a
slow reader never saw are dropped, never queued: a servo loop wants the newest image.
"""

from __future__ import annotations

import asyncio
import threading
import time

from robotap.deadlines import within
from robotap.drivers.errors import CameraStalled, DeviceDisconnected, DriverError
from robotap.drivers.protocols import Frame


class LatestFrame:
    def __init__(self, device: str) -> None:
        self.device = device
        self._lock = threading.Lock()
        self._frame: Frame | None = None
        self._seq = 0
        self._waiters: list[tuple[asyncio.AbstractEventLoop, asyncio.Future[None]]] = []
        self._finished: DriverError | None = None
        self.published = 0
        self.last_publish_ns = 0

    def publish(self, frame: Frame) -> None:
        """From the capture thread: `frame` is now the latest."""
        with self._lock:
            self._frame = frame
            self._seq += 1
            self.published += 1
            self.last_publish_ns = time.monotonic_ns()
            waiters, self._waiters = self._waiters, []
        for loop, fut in waiters:
            loop.call_soon_threadsafe(_wake, fut)

    def finish(self, error: DriverError) -> None:
        """From the capture thread: no more frames will come, because of `error`."""
        with self._lock:
            self._finished = error
            waiters, self._waiters = self._waiters, []
        for loop, fut in waiters:
            loop.call_soon_threadsafe(_wake, fut)

    async def next_after(self, seq: int, timeout_s: float) -> tuple[Frame, int]:
        """(frame, its seq) with seq > `seq`; CameraStalled after `timeout_s` without one."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            with self._lock:
                if self._frame is not None and self._seq > seq:
                    return self._frame, self._seq
                if self._finished is not None:
                    raise self._finished
                fut: asyncio.Future[None] = loop.create_future()
                self._waiters.append((loop, fut))
            remaining = deadline - loop.time()
            try:
                if remaining <= 0:
                    raise TimeoutError
                await within(fut, remaining)
            except TimeoutError:
                with self._lock:
                    self._waiters = [w for w in self._waiters if w[1] is not fut]
                    if self._frame is not None and self._seq > seq:
                        return self._frame, self._seq
                raise CameraStalled(self.device, f"no new frame within {timeout_s:g} s "
                                    f"({self.published} frames so far)") from None


def _wake(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


class LatestFrameCamera:
    """What cameras with a capture thread share (Basler, OpenCV): the thread `publish()`es
    into `_latest`, `read()` hands over the newest frame. Counts: `delivered` frames
    returned, `dropped` frames captured that no `read()` returned (superseded by newer).

    config: has `frame_timeout_s` and `first_frame_timeout_s` (the first frame of a camera
    just started may take longer: exposure, negotiation)."""

    def __init__(self, config, device: str) -> None:
        self.config = config
        self.device = device
        self._latest = LatestFrame(device)
        self._last_seq = 0
        self._running = threading.Event()
        self._thread: threading.Thread | None = None
        self.delivered = 0
        self.dropped = 0

    async def read(self) -> Frame:
        if self._thread is None:
            raise DeviceDisconnected(self.device, "not open (call open() first)")
        timeout_s = (self.config.frame_timeout_s if self._last_seq else
                     max(self.config.frame_timeout_s, self.config.first_frame_timeout_s))
        frame, seq = await self._latest.next_after(self._last_seq, timeout_s)
        self.dropped += seq - self._last_seq - 1
        self._last_seq = seq
        self.delivered += 1
        return frame
