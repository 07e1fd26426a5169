"""Velocity limits for every command the controller sends: per-axis speed limits, an
acceleration (rate) limit, a deadband, and non-finite rejection. Pure: the caller keeps the
previous command and the time since it.

Axis groups follow `jacobian.py`: 4-DoF (x, y, z | rz), 6-DoF (x, y, z | rx, ry, rz); the first
three are linear (m/s), the rest angular (rad/s).
"""

from __future__ import annotations

import functools
from typing import Annotated, NamedTuple

import msgspec
import numpy as np

__all__ = ["ControlLimits", "ClampReport", "ClampResult", "axis_limits", "clamp_velocity"]

_Positive = Annotated[float, msgspec.Meta(gt=0.0)]
_NonNegative = Annotated[float, msgspec.Meta(ge=0.0)]


class ControlLimits(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """max_linear_speed: m/s per linear axis. max_angular_speed: rad/s per angular axis.
    max_speed_per_axis: optional [dof] per-axis limits that replace the two above.
    max_linear_accel, max_angular_accel: m/s², rad/s²; the rate limiter lets each axis move at
        most accel * dt from the previous command (None disables it).
    linear_deadband, angular_deadband: requested components smaller than this become 0 (0
        disables it; a deadband holds the arm still against tracker jitter, but also stops the
        servo that much short of the goal).
    max_dt_s: the rate limiter never uses a dt longer than this (after a pause the command
        ramps up again rather than jumping).
    preserve_direction: a command over a speed limit is scaled down as a whole (by the
        largest factor that brings every axis within its limit) instead of clipped axis by
        axis. Clipping saturates the translation while the rotation passes, so a servo turns
        before it moves: a target at the image's edge is swept out of view. Off by default.
    """

    # Upper bounds: nothing a collaborative arm should be asked for (a Panda's Cartesian
    # limits are 1.7 m/s and 2.5 rad/s); a typo of 100 must be an error, not a command.
    max_linear_speed: Annotated[float, msgspec.Meta(gt=0.0, le=2.0)] = 0.1
    max_angular_speed: Annotated[float, msgspec.Meta(gt=0.0, le=6.3)] = 0.5
    max_speed_per_axis: tuple[Annotated[float, msgspec.Meta(gt=0.0, le=6.3)], ...] | None = None
    max_linear_accel: Annotated[float, msgspec.Meta(gt=0.0, le=20.0)] | None = 0.5
    max_angular_accel: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] | None = 2.0
    linear_deadband: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.0
    angular_deadband: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.0
    max_dt_s: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.2
    preserve_direction: bool = False


class ClampReport(NamedTuple):
    """What the clamp changed, per axis ([dof] bool arrays), and why the command is zero if it
    was rejected (`reason` '' otherwise)."""

    speed_limited: np.ndarray
    accel_limited: np.ndarray
    deadbanded: np.ndarray
    reason: str

    @property
    def changed(self) -> bool:
        return bool(
            self.reason
            or self.speed_limited.any()
            or self.accel_limited.any()
            or self.deadbanded.any()
        )


class ClampResult(NamedTuple):
    velocity: np.ndarray
    report: ClampReport


@functools.lru_cache(maxsize=64)
def axis_limits(limits: ControlLimits, dof: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-axis (max speed, max accel (inf = none), deadband), each [dof] float64 (read-only,
    cached per limits and dof)."""
    if dof not in (4, 6):
        raise ValueError(f"axis_limits: dof must be 4 or 6, got {dof}")
    linear = np.arange(dof) < 3
    if limits.max_speed_per_axis is not None:
        if len(limits.max_speed_per_axis) != dof:
            raise ValueError(
                f"ControlLimits.max_speed_per_axis has {len(limits.max_speed_per_axis)} entries, "
                f"the command has {dof} axes"
            )
        speed = np.array(limits.max_speed_per_axis, dtype=np.float64)
    else:
        speed = np.where(linear, limits.max_linear_speed, limits.max_angular_speed)
    lin_a = np.inf if limits.max_linear_accel is None else limits.max_linear_accel
    ang_a = np.inf if limits.max_angular_accel is None else limits.max_angular_accel
    accel = np.where(linear, lin_a, ang_a)
    deadband = np.where(linear, limits.linear_deadband, limits.angular_deadband)
    for a in (speed, accel, deadband):
        a.flags.writeable = False
    return speed, accel, deadband


def clamp_velocity(
    velocity: np.ndarray,
    previous: np.ndarray | None,
    dt_s: float,
    limits: ControlLimits,
) -> ClampResult:
    """Limit a requested command.

    velocity: [dof] requested command. previous: [dof] the command sent last (None or
    non-finite entries count as 0). dt_s: seconds since it (clipped to [0, max_dt_s]).
    Order: reject non-finite (zero command, reason set), deadband, per-axis speed limit, rate
    limit around `previous`, speed limit again (so the output is within the speed limits even
    if `previous` was not). Guarantees |out_i| <= max_speed_i, and |out_i - previous_i| <=
    max_accel_i * dt when `previous` was itself within the speed limits.
    """
    v = np.asarray(velocity, dtype=np.float64)
    dof = v.shape[0]
    speed, accel, deadband = axis_limits(limits, dof)
    none = np.zeros(dof, dtype=bool)
    if not np.isfinite(v).all():
        bad = [i for i in range(dof) if not np.isfinite(v[i])]
        return ClampResult(
            np.zeros(dof),
            ClampReport(none, none, none, f"non-finite velocity request on axes {bad}: {v.tolist()}"),
        )
    if previous is None:
        prev = np.zeros(dof)
    else:
        prev = np.asarray(previous, dtype=np.float64)
        if prev.shape != (dof,):
            raise ValueError(f"clamp_velocity: previous has shape {prev.shape}, expected ({dof},)")
        prev = np.where(np.isfinite(prev), prev, 0.0)
    dt = float(dt_s) if np.isfinite(dt_s) else 0.0
    dt = min(max(dt, 0.0), limits.max_dt_s)

    deadbanded = (np.abs(v) < deadband) & (v != 0.0)
    out = np.where(deadbanded, 0.0, v)
    speed_limited = np.abs(out) > speed
    if limits.preserve_direction and speed_limited.any():
        out = out * float(np.min(np.where(out != 0.0, speed / np.maximum(np.abs(out), 1e-300),
                                          np.inf)))
    out = np.minimum(np.maximum(out, -speed), speed)
    # inf * 0 is NaN: an axis without an acceleration limit gets an infinite step at any dt.
    step = accel * dt if dt > 0.0 else np.where(np.isinf(accel), np.inf, 0.0)
    lo = prev - step
    hi = prev + step
    accel_limited = (out < lo) | (out > hi)
    out = np.minimum(np.maximum(out, lo), hi)
    over = np.abs(out) > speed
    if over.any():
        speed_limited |= over
        out = np.minimum(np.maximum(out, -speed), speed)
    return ClampResult(out, ClampReport(speed_limited, accel_limited, deadbanded, ""))
