"""The arm's last line of defence: which command, if any, may reach the robot this period.

Pure: the arm actor feeds it the newest servo and force commands, the newest heartbeats and
the stop latch, and sends what it returns. Zero velocity is the answer whenever anything is
stale, silent or stopped; the rate limiter is bypassed for that zero (a protective stop must
not ramp), and the arm stays stopped until every input is fresh again.

Freshness is judged by arrival, not by the sender's claims: a command's age is the time since
this process received it (`Twist.received_ns`, the local clock), and heartbeats count from
their arrival too. A sender's stamps are checked once, at the door (`admit_command`): a
command stamped in the future beyond `max_clock_skew_s`, or already older than the timeout
when it arrives, is refused, so a far-future stamp can never keep a command alive.
"""

from __future__ import annotations

from typing import Annotated, NamedTuple

import msgspec
import numpy as np

from robotap.algorithms.limits import ControlLimits, clamp_velocity

_Positive = Annotated[float, msgspec.Meta(gt=0.0)]
# The actors between a camera frame and an arm command: any of them silent means the arm
# moves on a dead loop.
CONTROL_PATH = ("camera", "tracker", "sequencer", "servo", "arm")


class WatchdogConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """period_s: arm control period (the paper: 10 Hz).
    command_timeout_s: a servo command older than this (by its stamp) is not used.
    max_track_age_s: a command derived from a camera frame captured longer ago than this is
        not used (stale tracks: a slow or dead tracker).
    heartbeat_timeout_s: an actor in `required_actors` silent for longer is taken as dead.
    max_clock_skew_s: how far in the future (on this process's clock) a command's stamps may
        be before the command is refused: processes on one host share the monotonic clock,
        so anything beyond scheduling jitter is a wrong or hostile clock.
    required_actors: actors whose silence latches a protective stop. Default: the control
        path (`CONTROL_PATH`), so a lost camera, tracker or brain stops the robot in every
        config that does not say otherwise; [] turns it off (unit rigs).
    """

    period_s: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.1
    command_timeout_s: Annotated[float, msgspec.Meta(gt=0.0, le=2.0)] = 0.15
    max_track_age_s: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.5
    heartbeat_timeout_s: Annotated[float, msgspec.Meta(gt=0.0, le=30.0)] = 1.5
    max_clock_skew_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.05
    required_actors: list[str] = msgspec.field(default_factory=lambda: list(CONTROL_PATH))


class Twist(NamedTuple):
    """A command as the watchdog sees it: values [dof], stamp ns, capture ns of its frame;
    received_ns: when this process received it (local clock; what its age is judged by;
    -1 = use the stamp, for callers that have no receive time); wall_ns / compute_ns:
    wall-clock read time of that frame and the tracker compute inside the latency (for
    measurement only)."""

    values: np.ndarray
    stamp_ns: int
    capture_ns: int
    wall_ns: int = -1
    compute_ns: int = 0
    received_ns: int = -1


class ForceOverride(NamedTuple):
    active: bool
    vz: float
    stamp_ns: int
    received_ns: int = -1


def admit_command(received_ns: int, stamp_ns: int, capture_ns: int, cfg: WatchdogConfig) -> str:
    """Why a command that arrived at `received_ns` (local clock) must be refused, or "".

    stamp_ns: the sender's stamp; capture_ns: the capture time of the frame it derives from
    (-1: none). Refused: stamps further in the future than `max_clock_skew_s` (a future stamp
    would otherwise look fresh for as long as the sender likes), or a command already past
    `command_timeout_s` when it arrives (its age from then on is counted from its arrival).
    """
    skew_ns = cfg.max_clock_skew_s * 1e9
    if stamp_ns - received_ns > skew_ns:
        return f"stamped {(stamp_ns - received_ns) / 1e9:.3f} s in the future"
    if received_ns - stamp_ns > cfg.command_timeout_s * 1e9:
        return f"already {(received_ns - stamp_ns) / 1e9:.3f} s old on arrival"
    if capture_ns >= 0 and capture_ns - received_ns > skew_ns:
        return f"its frame is stamped {(capture_ns - received_ns) / 1e9:.3f} s in the future"
    # An old frame is `arm_command`'s to judge, every period ("tracks stale").
    return ""


class WatchdogDecision(NamedTuple):
    velocity: np.ndarray  # [dof], what to send
    moving: bool          # False: the zero is a stop, not a servo output of zero
    reason: str           # why it stopped ("" when moving), or what the clamp changed
    # A required actor is silent: not a transient, the arm actor latches a protective stop.
    escalate: bool = False


def arm_command(now_ns: int, servo: Twist | None, force: ForceOverride | None,
                last_heartbeat_ns: dict[str, int], stop_reason: str,
                previous: np.ndarray | None, cfg: WatchdogConfig, limits: ControlLimits,
                dof: int = 4) -> WatchdogDecision:
    """Decide the command for this control period.

    servo: newest admitted servo twist (camera frame) or None; force: newest force-phase
    override; last_heartbeat_ns: actor name -> when its newest heartbeat arrived (local
    clock); stop_reason: non-empty
    while a protective stop is latched; previous: [dof] last command sent (for the rate limit).
    """
    zero = np.zeros(dof)
    if stop_reason:
        return WatchdogDecision(zero, False, f"protective stop: {stop_reason}")
    for actor in cfg.required_actors:
        seen = last_heartbeat_ns.get(actor)
        if seen is None:
            return WatchdogDecision(zero, False, f"actor {actor} has not reported")
        if now_ns - seen > cfg.heartbeat_timeout_s * 1e9:
            return WatchdogDecision(
                zero, False, f"actor {actor} silent for {(now_ns - seen) / 1e9:.2f} s", True)
    if servo is None:
        return WatchdogDecision(zero, False, "no servo command yet")
    age = (now_ns - (servo.received_ns if servo.received_ns >= 0 else servo.stamp_ns)) / 1e9
    if age > cfg.command_timeout_s:
        return WatchdogDecision(zero, False, f"servo command stale ({age:.3f} s old)")
    if servo.capture_ns >= 0:
        track_age = (now_ns - servo.capture_ns) / 1e9
        if track_age > cfg.max_track_age_s:
            return WatchdogDecision(zero, False, f"tracks stale ({track_age:.3f} s since capture)")
    v = np.asarray(servo.values, np.float64)
    if v.shape != (dof,):
        return WatchdogDecision(zero, False, f"servo command has {v.shape[0]} axes, arm takes {dof}")
    if force is not None and force.active:
        arrived = force.received_ns if force.received_ns >= 0 else force.stamp_ns
        if (now_ns - arrived) / 1e9 > cfg.command_timeout_s or force.stamp_ns - now_ns > (
                cfg.max_clock_skew_s * 1e9):
            return WatchdogDecision(zero, False, "force command stale during a force phase")
        v = v.copy()
        v[2] = force.vz  # the paper's force phase replaces the vertical servo component
    prev = zero if previous is None else previous
    out, report = clamp_velocity(v, prev, cfg.period_s, limits)
    if report.reason:
        return WatchdogDecision(zero, False, report.reason)
    notes = []
    if report.speed_limited.any():
        notes.append("speed-limited")
    if report.accel_limited.any():
        notes.append("rate-limited")
    return WatchdogDecision(out, True, ", ".join(notes))
