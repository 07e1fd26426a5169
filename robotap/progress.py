"""Progress of the steps a user waits for (recording demos, tracking, clustering, episodes):
a bar on a terminal, and where the output is not one (a log file, CI, `| tee`), one plain
line every `every_s` seconds, so a run never looks hung for minutes."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """`update(done, note)` as work goes, `close()` at the end (or use it as a context).

    total: the amount of work (frames, phases, demos); unit: what it counts. enabled=False
    shows nothing. On a terminal it is a tqdm bar; otherwise `label: done/total unit (pct),
    elapsed, note` lines to `stream`, at most one every `every_s` seconds, plus the last."""

    def __init__(self, total: int, label: str, unit: str = "", *, enabled: bool = True,
                 stream: TextIO | None = None, every_s: float = 5.0,
                 clock=time.monotonic) -> None:
        self.total, self.label, self.unit = max(int(total), 0), label, unit
        self.stream = stream if stream is not None else sys.stderr
        self.every_s, self.clock = every_s, clock
        self.done, self.note = 0, ""
        self.start = self.clock()
        self._last_line = -float("inf")
        self._bar = None
        self.enabled = enabled
        if enabled and _is_terminal(self.stream):
            from tqdm import tqdm

            self._bar = tqdm(total=self.total, desc=label, unit=unit or "it", file=self.stream,
                             mininterval=1.0)

    def update(self, done: int, note: str = "") -> None:
        self.done, self.note = int(done), note
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.n = self.done
            self._bar.set_postfix_str(note, refresh=False)
            self._bar.refresh()
        elif self.clock() - self._last_line >= self.every_s:
            self._line()

    def close(self) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.close()
        else:
            self._line()

    def line(self) -> str:
        """The plain line for the current state."""
        pct = f" ({100 * self.done / self.total:.0f} %)" if self.total else ""
        unit = f" {self.unit}" if self.unit else ""
        note = f", {self.note}" if self.note else ""
        return (f"{self.label}: {self.done}/{self.total}{unit}{pct}, "
                f"{self.clock() - self.start:.0f} s{note}")

    def _line(self) -> None:
        self._last_line = self.clock()
        print(self.line(), file=self.stream, flush=True)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _is_terminal(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False
