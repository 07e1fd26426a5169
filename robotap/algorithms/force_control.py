"""Force-feedback phase (appendix "Extracting motion from demonstrations"): during a force stage
the vertical component of the servo command is replaced by a P-controller holding a contact
force (paper: 1.5 N), and the stage may not advance to the next demo frame unless the measured
force is within +-0.3 N of that target.

Sign conventions. `measured_force_n` is the vertical contact force the tool feels, positive
when pressing into the scene (the sensor's compressive reading; the force driver flips its sign
if needed). The command is the z axis of the servo's action frame (`jacobian.py`), where +z moves
away from the scene; pressing harder is therefore -z (`press_direction = -1`).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, NamedTuple

import msgspec
import numpy as np

__all__ = [
    "ForceParams",
    "ForceCommand",
    "force_p_control",
    "force_within_tolerance",
    "apply_force_override",
]

Z_AXIS = 2  # index of z in both the 4- and the 6-DoF command


class ForceParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """target_force_n: the force held when a stage does not name its own (paper: 1.5 N).
    tolerance_n: |measured - target| within which the stage may advance (paper: 0.3 N).
    gain: m/s of z command per newton of force error.
    max_speed: m/s, the P-controller's own clamp (the arm's limits apply on top).
    press_direction: the sign of z that presses into the scene.
    """

    target_force_n: Annotated[float, msgspec.Meta(ge=0.0, le=100.0)] = 1.5
    tolerance_n: Annotated[float, msgspec.Meta(gt=0.0, le=50.0)] = 0.3
    gain: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.005
    max_speed: Annotated[float, msgspec.Meta(gt=0.0, le=0.5)] = 0.02
    press_direction: Literal[-1, 1] = -1


_DEFAULT_FORCE = ForceParams()  # frozen: safe to share as a default


class ForceCommand(NamedTuple):
    """vz: the z command (m/s). error_n: target - measured (NaN if the reading was not finite).
    within_tolerance: the force gate of the stage machine. reason: '' or why vz is 0."""

    vz: float
    error_n: float
    within_tolerance: bool
    reason: str


def force_within_tolerance(
    measured_force_n: float, target_force_n: float, params: ForceParams = _DEFAULT_FORCE
) -> bool:
    """True when |measured - target| <= tolerance (False for a non-finite reading)."""
    if not math.isfinite(measured_force_n):
        return False
    return abs(measured_force_n - target_force_n) <= params.tolerance_n


def force_p_control(
    measured_force_n: float,
    target_force_n: float | None = None,
    params: ForceParams = _DEFAULT_FORCE,
) -> ForceCommand:
    """vz = press_direction * gain * (target - measured), clipped to +-max_speed.

    A non-finite reading gives vz = 0 (hold, neither press nor retract blindly) and a reason.
    """
    target = params.target_force_n if target_force_n is None else float(target_force_n)
    f = float(measured_force_n)
    if not math.isfinite(f):
        return ForceCommand(0.0, math.nan, False, f"force reading is not finite ({f})")
    error = target - f
    vz = params.press_direction * params.gain * error
    vz = min(max(vz, -params.max_speed), params.max_speed)
    return ForceCommand(vz, error, abs(error) <= params.tolerance_n, "")


def apply_force_override(velocity: np.ndarray, vz: float) -> np.ndarray:
    """A copy of `velocity` ([4] or [6]) with its z component replaced by `vz`."""
    out = np.array(velocity, dtype=np.float64)
    out[Z_AXIS] = vz
    return out
