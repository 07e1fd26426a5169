"""The runtime process's CPU scheduling (`[runtime.priority]`, Linux).

A capture-to-command chain of a millisecond or two is only as fast as the scheduler lets it
be: with other work on every core, a process at the default policy waits out the others'
time slices mid-chain (measured on the 2-core sim with two busy-loop processes alongside:
p99 11.2 and 13.2 ms in two runs, 4.64 ms at "fifo"; README, "Latency"). A real-time policy is how robot control processes
run (libfranka asks for SCHED_FIFO on a PREEMPT_RT kernel): `policy = "fifo"` with
`rt_priority` puts this process ahead of every normal one. `policy = "nice"` only raises its
share (no privilege needed to lower a priority, CAP_SYS_NICE to raise it).

Applied once, at start-up, before any thread is created, so every thread of the process
(zenoh's, the Rerun logger's, the tracker's) inherits it: on Linux policy and niceness are
per thread.
"""

from __future__ import annotations

import os
from typing import Annotated, Literal

import msgspec

__all__ = ["ProcessPriority", "SchedulingError", "apply_priority"]


class ProcessPriority(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """policy: "default" (leave the scheduler alone), "nice" (SCHED_OTHER at niceness `nice`),
    "fifo" or "rr" (SCHED_FIFO / SCHED_RR at `rt_priority`).
    nice: -20 (most favoured) .. 19; used with policy "nice". Below the current niceness needs
        CAP_SYS_NICE or an RLIMIT_NICE (`ulimit -e`).
    rt_priority: 1 .. 99; used with "fifo" and "rr". Needs CAP_SYS_NICE or an RLIMIT_RTPRIO
        (`ulimit -r`, e.g. `@realtime - rtprio 80` in /etc/security/limits.conf).
    """

    policy: Literal["default", "nice", "fifo", "rr"] = "default"
    nice: Annotated[int, msgspec.Meta(ge=-20, le=19)] = 0
    rt_priority: Annotated[int, msgspec.Meta(ge=1, le=99)] = 10


class SchedulingError(RuntimeError):
    """The scheduling the config asks for cannot be had; the message says why and what to do."""


def apply_priority(priority: ProcessPriority) -> str:
    """Set this process's (calling thread's, inherited by threads started later) scheduling.

    Returns what was set, for the start-up line ('' for "default"). Raises SchedulingError
    when the OS refuses or lacks the call: a config that asks for real time and silently
    runs without it would give the latencies it was meant to prevent.
    """
    if priority.policy == "default":
        return ""
    if priority.policy == "nice":
        if not hasattr(os, "setpriority"):
            raise SchedulingError("runtime.priority.policy = 'nice': this OS has no setpriority")
        try:
            os.setpriority(os.PRIO_PROCESS, 0, priority.nice)
        except PermissionError as exc:
            raise SchedulingError(
                f"runtime.priority.nice = {priority.nice}: refused ({exc.strerror}); raising a "
                f"priority needs CAP_SYS_NICE or an RLIMIT_NICE (`ulimit -e`, limits.conf "
                f"'nice'), or use policy = 'default'") from exc
        return f"nice {os.getpriority(os.PRIO_PROCESS, 0)}"
    if not hasattr(os, "sched_setscheduler"):
        raise SchedulingError(
            f"runtime.priority.policy = {priority.policy!r}: this OS has no sched_setscheduler "
            f"(Linux only)")
    policy = os.SCHED_FIFO if priority.policy == "fifo" else os.SCHED_RR
    try:
        os.sched_setscheduler(0, policy, os.sched_param(priority.rt_priority))
    except PermissionError as exc:
        raise SchedulingError(
            f"runtime.priority.policy = {priority.policy!r} at rt_priority "
            f"{priority.rt_priority}: refused ({exc.strerror}); real-time scheduling needs "
            f"CAP_SYS_NICE or an RLIMIT_RTPRIO of at least {priority.rt_priority} (`ulimit -r`; "
            f"'@realtime - rtprio 80' in /etc/security/limits.conf), or use policy = "
            f"'default'") from exc
    except OSError as exc:  # EINVAL: a kernel or container without real-time classes
        raise SchedulingError(
            f"runtime.priority.policy = {priority.policy!r}: the kernel refused it "
            f"({exc.strerror})") from exc
    return f"SCHED_{priority.policy.upper()} priority {os.sched_getparam(0).sched_priority}"
