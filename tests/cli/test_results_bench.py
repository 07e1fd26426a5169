"""`robotap-bench results`: the busy-loop processes of `--busy` run for exactly each row."""

import importlib.util
import subprocess
from pathlib import Path

import pytest

# Loaded by path: benchmarks/ is not a package on the test workers' path.
_SPEC = importlib.util.spec_from_file_location(
    "results_bench", Path(__file__).resolve().parents[2] / "benchmarks" / "results.py")
results = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(results)


class FakeHog:
    alive = 0

    def __init__(self, cmd):
        assert "while True" in cmd[-1]
        FakeHog.alive += 1
        self.killed = False

    def kill(self):
        self.killed = True

    def wait(self):
        FakeHog.alive -= 1


def test_busy_processes_run_during_the_row_and_are_stopped_after_it(monkeypatch, tmp_path):
    seen = {}

    def fake_run(cmd, **kw):
        seen["alive"] = FakeHog.alive
        return subprocess.CompletedProcess(cmd, 1, "", "boom")

    monkeypatch.setattr(results.subprocess, "Popen", FakeHog)
    monkeypatch.setattr(results.subprocess, "run", fake_run)
    args = results.parse_args(["--tasks", "insert", "--busy", "2",
                               "--runs-dir", str(tmp_path)])
    row = results.run_row("insert", None, args)
    assert seen["alive"] == 2 and FakeHog.alive == 0
    assert row["error"].startswith("exit 1")


def test_busy_must_be_a_small_count():
    with pytest.raises(SystemExit):
        results.parse_args(["--busy", "-1"])


def test_a_run_stopped_by_the_arm_says_why_not_that_it_ran_out_of_time():
    base = {"seed": 2000, "success": False, "plan_outcome": "running", "score": {}}
    assert "time limit" in results._failure({**base, "reason": "duration 90 s reached"})
    stop = results._failure({**base, "reason": "protective stop: sim arm: joint 4 reached "
                                              "its position limit"})
    assert stop.startswith("2000: protective stop: sim arm: joint 4")
