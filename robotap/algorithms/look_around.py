"""An extension of the stage machine (algorithms/stage_machine.py): look around for a stage's
points instead of standing still while none of its demos can be chosen."""

from __future__ import annotations

import math
from typing import Annotated

import msgspec
import numpy as np

_NonNegSeconds = Annotated[float, msgspec.Meta(ge=0.0, le=86400.0)]


class SearchParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """An extension: look around for a stage's points instead of waiting for them.

    A wrist camera's view is partly covered by the gripper and what it holds; after a grasp
    the next target can lie right behind them. When no demo can be chosen for `after_s`, the
    camera turns about its optical axis at `yaw_rate` rad/s (which moves the covered part of
    the view over the scene), sweeping +-`sweep_rad` (first one way, then the other, then
    back), until the points are in view or `StageTimeouts.select_s` runs out. yaw_rate 0
    (default): stand still, as the paper's controller does. While it turns, the camera also
    backs away along its optical axis at `rise_speed` m/s for `rise_s` seconds, starting
    `rise_after_s` into the look-around: a target beyond the image's edge, or under the held
    object near the image centre, is not brought into view by turning about the centre, but
    is by a wider view. Starting the rise after the first sweep (`rise_after_s` =
    `sweep_rad` / `yaw_rate`) keeps the camera at the demos' height wherever turning finds
    the points: a stage that starts its follow phase farther away than the demos were
    follows at another image scale, which the classical tracker follows less well.
    """

    yaw_rate: Annotated[float, msgspec.Meta(ge=0.0, le=6.3)] = 0.0
    after_s: _NonNegSeconds = 1.0
    sweep_rad: Annotated[float, msgspec.Meta(gt=0.0, le=math.pi)] = math.pi / 2
    rise_speed: Annotated[float, msgspec.Meta(ge=0.0)] = 0.0
    rise_s: _NonNegSeconds = 0.0
    rise_after_s: _NonNegSeconds = 0.0


def search_command(waited_s: float, params: SearchParams, dof: int) -> np.ndarray | None:
    """The look-around's camera velocity [dof] after `waited_s` without usable points (the
    action frame: z along the optical axis, the yaw last), or None while it stands still."""
    yaw = search_yaw_rate(waited_s, params)
    if yaw == 0.0:
        return None
    look = np.zeros(dof)
    look[-1] = yaw  # about the optical axis: the last entry, 4- or 6-DoF
    if params.rise_after_s <= waited_s - params.after_s < params.rise_after_s + params.rise_s:
        look[2] = -params.rise_speed  # back away: a wider view
    return look


def search_yaw_rate(waited_s: float, params: SearchParams) -> float:
    """The yaw rate (rad/s) of the look-around after `waited_s` without a choice: 0 before
    `after_s`, then +rate for one sweep, -rate for two (to the other side), +rate for two..."""
    if params.yaw_rate <= 0.0 or waited_s < params.after_s:
        return 0.0
    sweep_s = params.sweep_rad / params.yaw_rate
    t = waited_s - params.after_s
    if t < sweep_s:
        return params.yaw_rate
    leg = int((t - sweep_s) // (2 * sweep_s))
    return -params.yaw_rate if leg % 2 == 0 else params.yaw_rate
