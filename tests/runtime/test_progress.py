"""Progress off a terminal: a plain line at most every `every_s`, and the last one on close."""

import io

from robotap.progress import Progress


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_off_a_terminal_a_line_every_few_seconds_and_the_last_on_close():
    out, clock = io.StringIO(), Clock()
    with Progress(100, "tracking demos", "frames", stream=out, every_s=5.0, clock=clock) as p:
        for done in range(1, 101):
            clock.t += 0.25  # 25 s in all
            p.update(done, f"demo {done // 20}")
    lines = out.getvalue().splitlines()
    assert lines[0] == "tracking demos: 1/100 frames (1 %), 0 s, demo 0"
    assert lines[-1] == "tracking demos: 100/100 frames (100 %), 25 s, demo 5"
    assert len(lines) == 6  # at 0.25 s, then 5.25, 10.25, 15.25, 20.25 s, and the last


def test_disabled_shows_nothing_and_an_unknown_total_has_no_percentage():
    out = io.StringIO()
    with Progress(10, "x", stream=out, enabled=False) as p:
        p.update(5)
    assert out.getvalue() == ""
    out = io.StringIO()
    with Progress(0, "clustering", "phases", stream=out, clock=Clock()) as p:
        pass
    assert out.getvalue() == "clustering: 0/0 phases, 0 s\n"
