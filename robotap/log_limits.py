"""Warnings that cannot flood: a sender that repeats a bad message 10,000 times a second gets
one line a second, each saying how many were held back. Logging only; nothing here changes
what is counted or dropped."""

from __future__ import annotations

import logging
import time


class RateLimitedLog:
    """`warn(key, msg, *args)` logs at most once per `interval_s` per `key` (wall clock); the
    next line that gets through says how many were suppressed meanwhile."""

    def __init__(self, logger: logging.Logger, interval_s: float = 1.0) -> None:
        if not interval_s > 0:
            raise ValueError(f"interval_s must be > 0, got {interval_s}")
        self.logger = logger
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def warn(self, key: str, msg: str, *args: object) -> bool:
        """Log `msg % args` at WARNING unless `key` logged within the interval; returns
        whether it did."""
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self.interval_s:
            self._held[key] = self._held.get(key, 0) + 1
            return False
        self._last[key] = now
        held = self._held.pop(key, 0)
        if held:
            msg = f"{msg} ({held} more like it in the last {now - last:.1f} s)"
        self.logger.warning(msg, *args)
        return True
