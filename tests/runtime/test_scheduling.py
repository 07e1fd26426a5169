"""`[runtime.priority]`: the process's scheduling is what the config asks, or start-up fails
saying why. Each case runs in a child process: the test worker's own priority stays as it is."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import msgspec
import pytest

from robotap.scheduling import ProcessPriority, SchedulingError, apply_priority

linux_only = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux only")


def _child(priority: dict) -> dict:
    """Apply `priority` in a fresh interpreter; report what the OS then says of it and of a
    thread started afterwards."""
    code = f"""
import json, os, threading
from robotap.scheduling import ProcessPriority, SchedulingError, apply_priority
import msgspec
p = msgspec.convert({priority!r}, ProcessPriority)
try:
    said = apply_priority(p)
except SchedulingError as exc:
    print(json.dumps({{"error": str(exc)}})); raise SystemExit(0)
seen = {{}}
def look():
    seen["policy"] = os.sched_getscheduler(0)
    seen["nice"] = os.getpriority(os.PRIO_PROCESS, 0)
t = threading.Thread(target=look); t.start(); t.join()
print(json.dumps({{"said": said, "policy": os.sched_getscheduler(0),
                  "rt": os.sched_getparam(0).sched_priority,
                  "nice": os.getpriority(os.PRIO_PROCESS, 0), "thread": seen}}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@linux_only
def test_default_leaves_the_scheduler_alone():
    got = _child({})
    assert got["said"] == "" and got["policy"] == os.SCHED_OTHER
    assert got["nice"] == os.getpriority(os.PRIO_PROCESS, 0)  # inherited, unchanged


@linux_only
def test_nice_is_set_and_inherited_by_later_threads():
    # Raising niceness (lowering priority) needs no privilege.
    target = min(19, os.getpriority(os.PRIO_PROCESS, 0) + 3)
    got = _child({"policy": "nice", "nice": target})
    assert got["nice"] == target and got["thread"]["nice"] == target
    assert got["said"] == f"nice {target}"


def _may_use_fifo() -> bool:
    try:
        import resource
        if os.geteuid() == 0:
            return True
        return resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= 10
    except (ImportError, AttributeError):
        return False


@linux_only
def test_fifo_is_set_for_the_process_and_its_later_threads_or_refused_with_the_fix():
    got = _child({"policy": "fifo", "rt_priority": 10})
    if _may_use_fifo() and "error" not in got:
        assert got["policy"] == os.SCHED_FIFO and got["rt"] == 10
        assert got["thread"]["policy"] == os.SCHED_FIFO
        assert got["said"] == "SCHED_FIFO priority 10"
    else:  # no privilege here, or a container without real-time classes: a clear refusal
        assert "runtime.priority.policy = 'fifo'" in got["error"]


def test_a_refused_real_time_policy_names_the_key_and_the_fix(monkeypatch):
    def refuse(*_args):
        raise PermissionError(1, "Operation not permitted")
    monkeypatch.setattr(os, "sched_setscheduler", refuse, raising=False)
    with pytest.raises(SchedulingError) as err:
        apply_priority(ProcessPriority(policy="fifo", rt_priority=20))
    text = str(err.value)
    assert "runtime.priority.policy = 'fifo'" in text and "rt_priority 20" in text
    assert "RLIMIT_RTPRIO" in text and "ulimit -r" in text


def test_a_refused_nice_names_the_key(monkeypatch):
    def refuse(*_args):
        raise PermissionError(13, "Permission denied")
    monkeypatch.setattr(os, "setpriority", refuse, raising=False)
    with pytest.raises(SchedulingError, match=r"runtime.priority.nice = -5: refused"):
        apply_priority(ProcessPriority(policy="nice", nice=-5))


@pytest.mark.parametrize("bad, where", [({"policy": "realtime"}, "policy"),
                                         ({"policy": "fifo", "rt_priority": 0}, "rt_priority"),
                                         ({"policy": "nice", "nice": -21}, "nice")])
def test_bad_values_are_config_errors_naming_the_field(bad, where):
    with pytest.raises(msgspec.ValidationError, match=where):
        msgspec.convert(bad, ProcessPriority)


def test_the_runtime_refuses_to_start_without_the_scheduling_it_was_asked_for(
        tmp_path, monkeypatch, capsys):
    """The CLI: a refusal is exit 3 with the reason, before any actor starts."""
    from robotap.cli import runtime as cli

    def refuse(*_args):
        raise PermissionError(1, "Operation not permitted")
    monkeypatch.setattr(os, "sched_setscheduler", refuse, raising=False)
    cfg = tmp_path / "run.toml"
    cfg.write_text('[runtime]\nactors = ["camera"]\n[runtime.priority]\npolicy = "fifo"\n')
    rc = cli.main(["--config", str(cfg)])
    assert rc == cli.EXIT_START
    err = capsys.readouterr().err
    assert "runtime.priority.policy = 'fifo'" in err and "CAP_SYS_NICE" in err
