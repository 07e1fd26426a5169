"""Config of the Universal Robots driver (`[devices.ur]` in configs/ur_robotiq.toml)."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from robotap.drivers.frames import Extrinsics

Positive = Annotated[float, msgspec.Meta(gt=0)]


class URConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True,
               tag_field="driver", tag="ur"):
    """A UR (CB3 or e-Series) through ur-rtde; the robot in Remote Control mode."""

    host: str = "192.168.1.10"
    dof: Literal[4, 6] = 4
    # The wrist camera's pose w.r.t. the tool flange (tool0).
    camera: Extrinsics = Extrinsics()
    # Driver-side caps (UR e-Series: 1 m/s TCP speed limit in the default safety config).
    max_linear_speed: Annotated[float, msgspec.Meta(gt=0, le=1.0)] = 0.15
    max_angular_speed: Annotated[float, msgspec.Meta(gt=0, le=3.14)] = 0.6
    # speedL's tool acceleration (m/s^2) towards each new setpoint, and speedStop's
    # deceleration.
    acceleration: Annotated[float, msgspec.Meta(gt=0, le=5.0)] = 0.5
    stop_deceleration: Annotated[float, msgspec.Meta(gt=0, le=10.0)] = 1.0
    # ur-rtde's watchdog: the control script stops the robot if no command arrives at at
    # least this rate (the runtime commands at 10 Hz, stops included).
    watchdog_hz: Annotated[float, msgspec.Meta(gt=0.5, le=100.0)] = 4.0
    # RTDE update rate; -1: the robot's own (500 Hz e-Series, 125 Hz CB3).
    frequency: float = -1.0
    # The controller's clock (RTDE timestamp) must advance: frozen this long is a dead link.
    state_timeout_s: Annotated[float, msgspec.Meta(gt=0.01, le=5.0)] = 0.3
    # Zero the TCP offset at connect so poses are the flange's and the camera extrinsics
    # apply directly (a TCP set on the pendant would otherwise shift every command).
    tcp_at_flange: bool = True
