"""Configs of the Robotiq drivers (one TOML table each, see configs/franka_robotiq.toml)."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec
import numpy as np

Seconds = Annotated[float, msgspec.Meta(gt=0, le=60)]
Fraction = Annotated[float, msgspec.Meta(ge=0, le=1)]
Count = Annotated[int, msgspec.Meta(ge=0, le=255)]
DeviceId = Annotated[int, msgspec.Meta(ge=1, le=247)]


class RobotiqGripperConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True,
                           tag_field="driver", tag="robotiq_2f85"):
    """A Robotiq 2F-85 (or 2F-140: change `max_width` and the counts) on Modbus RTU."""

    # The USB-RS485 adapter; a udev symlink (docs/hardware.md) keeps the name stable.
    port: str = "/dev/robotiq_gripper"
    baudrate: int = 115200  # factory setting of the 2F grippers
    device_id: DeviceId = 9  # factory slave id
    # One request/response; the gripper answers in about 5 ms at 115200 baud. `retries`:
    # re-sends after a timeout (a silent gripper is then reported after
    # (retries + 1) * timeout_s).
    timeout_s: Seconds = 0.2
    retries: Annotated[int, msgspec.Meta(ge=0, le=5)] = 0
    # Activation (fingers open and close once to calibrate): about 2 s on a real gripper.
    activation_timeout_s: Seconds = 5.0
    # Activate at connect() if the gripper is not activated yet.
    activate_on_connect: bool = True
    # Width between the fingertips when fully open, m (2F-85: 85 mm).
    max_width: Annotated[float, msgspec.Meta(gt=0, le=0.3)] = 0.085
    # Position counts of the fully open and the just-closed (fingertips touching) fingers;
    # measure `closed_count` once on your unit (docs/hardware.md), it varies by a few counts.
    open_count: Count = 0
    closed_count: Count = 230
    # Default speed and force of every motion, as a fraction of the gripper's range
    # (2F-85: 20-150 mm/s, 20-235 N).
    speed: Fraction = 1.0
    force: Fraction = 0.5
    # How often wait_for_motion() polls the status.
    poll_period_s: Seconds = 0.02

    def __post_init__(self) -> None:
        if self.closed_count <= self.open_count:
            raise ValueError(f"closed_count {self.closed_count} must exceed open_count "
                             f"{self.open_count} (position counts grow as the gripper closes)")


class FT300Config(msgspec.Struct, forbid_unknown_fields=True, frozen=True,
                  tag_field="driver", tag="robotiq_ft300"):
    """A Robotiq FT 300 force-torque sensor on Modbus RTU."""

    port: str = "/dev/robotiq_ft"
    baudrate: int = 19200  # factory setting of the FT 300
    device_id: DeviceId = 9
    timeout_s: Seconds = 0.2
    retries: Annotated[int, msgspec.Meta(ge=0, le=5)] = 0
    # "stream": the sensor pushes 100 frames/s (read() returns the latest, no bus traffic);
    # "poll": read() reads registers 180-185 (about 60 reads/s at 19200 baud).
    mode: Literal["stream", "poll"] = "stream"
    # read() raises DeviceTimeout when the newest stream frame is older than this.
    stale_after_s: Seconds = 0.1
    # zero() averages this many samples (stream mode) as the bias.
    zero_samples: Annotated[int, msgspec.Meta(ge=1, le=1000)] = 10
    # Sensor axes in the end-effector (camera) frame: R such that w_ee = sign * R @ w_sensor
    # for forces and torques alike (rows: EE axes, columns: sensor axes). The FT 300 is
    # mounted coaxially with the flange; the camera looks along the tool axis, so this is
    # usually a rotation about z (measure it; docs/hardware.md "FT 300 frame check").
    rotation_ee_sensor: list[list[float]] = msgspec.field(
        default_factory=lambda: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    # -1 when the sensor reports the wrench the environment applies to the tool (the
    # protocol wants the wrench the arm applies to the tool, its opposite when static).
    sign: Literal[1, -1] = -1

    def __post_init__(self) -> None:
        r = np.asarray(self.rotation_ee_sensor, dtype=float)
        if r.shape != (3, 3):
            raise ValueError(f"rotation_ee_sensor must be 3x3, got shape {r.shape}")
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise ValueError(f"rotation_ee_sensor is not a rotation (orthonormal, det +1): "
                             f"{self.rotation_ee_sensor}")
