"""A run's bus traffic, every message lossless: `bus.log` beside the `.rrd` (`runtime.bus_log`).

Format (documented so that other tools can read it): a sequence of frames, each a 4-byte
big-endian length and then that many bytes of msgpack: the array `[key, t_ns, payload]`,
with `key` the topic's relative key (`camera/frame`), `t_ns` the time on the run's clock
(physics time in simulation) when the message was published or received in this process,
and `payload` the message exactly as the bus encodes it (msgspec msgpack of the topic's
Struct). The first frame is a header `["robotap-bus-log", 1, ""]`.

Writing happens on a thread (a 640x480 frame is 0.9 MB: 9 MB/s at 10 Hz), fed by a bounded
queue; a reader stops at a torn last frame (a killed run) and says so.
"""

from __future__ import annotations

import queue
import struct
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import msgspec

MAGIC = "robotap-bus-log"
VERSION = 1
_LENGTH = struct.Struct(">I")
MAX_FRAME_BYTES = 64 << 20  # one message; a 4K RGB frame is 25 MB


class LogRecord(NamedTuple):
    """key: the topic's relative key; t_ns: the run's clock; payload: the encoded message."""

    key: str
    t_ns: int
    payload: bytes


class RunLogError(ValueError):
    """A bus log that is not one, or is corrupt before its end (message names the file)."""


class RunLogWriter:
    """`write(key, t_ns, payload)` from the event loop; `close()` drains and closes.

    queue_size: messages waiting for the disk before `write` starts dropping (counted in
    `dropped`: a full disk must not stall the control loop)."""

    def __init__(self, path: str | Path, queue_size: int = 1024) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed by the writer thread
        self._queue: queue.Queue[bytes | None] = queue.Queue(queue_size)
        self.written = 0
        self.dropped = 0
        self.error: BaseException | None = None
        self._put_frame(msgspec.msgpack.encode([MAGIC, VERSION, b""]))
        self._thread = threading.Thread(target=self._drain, name="bus-log", daemon=True)
        self._thread.start()

    def write(self, key: str, t_ns: int, payload: bytes) -> None:
        try:
            self._queue.put_nowait(msgspec.msgpack.encode([key, int(t_ns), bytes(payload)]))
        except queue.Full:
            self.dropped += 1

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join()
        self._file.close()

    def _put_frame(self, frame: bytes) -> None:
        self._file.write(_LENGTH.pack(len(frame)))
        self._file.write(frame)

    def _drain(self) -> None:
        while (frame := self._queue.get()) is not None:
            if self.error is not None:
                continue
            try:
                self._put_frame(frame)
                self.written += 1
            except OSError as exc:  # a full disk: stop writing, keep the run going
                self.error = exc
        self._file.flush()


def read_runlog(path: str | Path) -> Iterator[LogRecord]:
    """The records of a bus log, in order. RunLogError if it is not one; a torn last frame
    (the writer was killed) ends the iteration quietly, with `truncated` set on the file's
    reader state (see `RunLogReader`)."""
    yield from RunLogReader(path)


class RunLogReader:
    """Iterates a bus log's records; `truncated` tells, after the iteration, whether the
    file ended inside a frame."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.truncated = False

    def __iter__(self) -> Iterator[LogRecord]:
        try:
            fh = open(self.path, "rb")  # noqa: SIM115 - closed below
        except OSError as exc:
            raise RunLogError(f"{self.path}: cannot read bus log: {exc.strerror or exc}") from None
        with fh:
            first = True
            while True:
                head = fh.read(_LENGTH.size)
                if not head:
                    return
                if len(head) < _LENGTH.size:
                    self.truncated = True
                    return
                (n,) = _LENGTH.unpack(head)
                if n > MAX_FRAME_BYTES:
                    raise RunLogError(f"{self.path}: frame of {n} bytes: not a bus log, or "
                                      "corrupt")
                body = fh.read(n)
                if len(body) < n:
                    self.truncated = True
                    return
                try:
                    key, t_ns, payload = msgspec.msgpack.decode(body, type=tuple[str, int, bytes])
                except msgspec.DecodeError as exc:
                    raise RunLogError(f"{self.path}: corrupt frame: {exc}") from None
                if first:
                    if key != MAGIC or t_ns != VERSION:
                        raise RunLogError(f"{self.path}: not a robotap bus log (header "
                                          f"{key!r} version {t_ns})")
                    first = False
                    continue
                yield LogRecord(key, t_ns, payload)
