"""Hardware behind small async protocols: `Camera`, `Arm`, `Gripper`, `ForceTorque`.

Control code depends only on these; backends live in one folder each (`robotap/drivers/sim/`
for the simulator). Every method is a coroutine so a backend may talk to a device without
blocking the event loop.

Units and frames
- Times: integer ns on the runtime's monotonic clock (`robotap.clock.Clock.now_ns`).
- End-effector (EE) frame = the wrist camera's optical frame (OpenCV convention): origin at
  the camera centre, x right in the image, y down in the image, z along the optical axis (out
  of the lens, towards the scene), rz a rotation about z. The servo's 4-DoF command
  [vx, vy, vz, wz] is therefore directly in image-aligned axes. A backend whose native tool
  frame differs (e.g. a Franka flange frame) converts with its fixed camera extrinsics.
- Velocity: [vx, vy, vz, wz] (m/s, rad/s) for a 4-DoF arm, or [vx, vy, vz, wx, wy, wz] for
  6-DoF, in the EE frame. The command is a setpoint velocity for the arm's impedance
  controller, held until the next command (the paper commands it at 10 Hz).
- Pose: position [3] m and unit quaternion [4] (w, x, y, z) of the EE frame in the robot base
  frame (z up).
- Wrench: [fx, fy, fz, tx, ty, tz] (N, N m) in the sensor frame, whose axes are the EE axes
  (origin at the sensor): the wrench the arm applies to the tool through the sensor, tared
  with the empty gripper. Holding a mass m gives fz ~ -m g (the arm holds it up, against +z);
  pressing the tool onto a surface in front of the camera with force F gives fz ~ +F.
- Gripper: width in m between the fingertips; opening = width / max_width in [0, 1]
  (1 = fully open).
- Camera frames: [H, W, 3] uint8 RGB with the capture timestamp in ns.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Frame:
    """An image and when it was captured (ns). `image`: [H, W, 3] uint8 RGB."""

    image: np.ndarray
    t_ns: int


@dataclass(frozen=True)
class ArmState:
    """position [3] m, quaternion [4] (w, x, y, z): EE frame in the base frame; velocity
    [6] (vx, vy, vz, wx, wy, wz) measured, in the EE frame; t_ns when measured."""

    position: np.ndarray
    quaternion: np.ndarray
    velocity: np.ndarray
    t_ns: int


@runtime_checkable
class Camera(Protocol):
    width: int
    height: int

    async def read(self) -> Frame:
        """The latest frame (a new one each call; may wait for the next capture)."""
        ...


@runtime_checkable
class Arm(Protocol):
    dof: int  # 4 (x, y, z, rz) or 6

    async def command_velocity(self, velocity: np.ndarray) -> None:
        """Hold EE-frame setpoint velocity `velocity` ([4] or [6], see module doc)."""
        ...

    async def read(self) -> ArmState:
        ...

    async def stop(self) -> None:
        """Zero velocity now (the setpoint stays where it is)."""
        ...


@runtime_checkable
class TeachableArm(Protocol):
    """An arm a person can move by hand (kinesthetic teaching: Franka guiding mode, UR
    freedrive, the sim's hand); velocity commands are refused while it is on."""

    async def set_teaching(self, enabled: bool) -> None:
        ...


@runtime_checkable
class Gripper(Protocol):
    max_width: float  # m

    async def set_width(self, width: float) -> None:
        """Move the fingers to `width` m (clipped to [0, max_width]); returns at once."""
        ...

    async def open(self) -> None:
        ...

    async def close(self) -> None:
        ...

    async def width(self) -> float:
        """Current width between the fingertips, m."""
        ...

    async def opening(self) -> float:
        """width / max_width, in [0, 1]."""
        ...

    async def is_holding(self) -> bool:
        """Closed on something: commanded narrower than it stands, and stalled on an object."""
        ...


@runtime_checkable
class ForceTorque(Protocol):
    async def read(self) -> tuple[np.ndarray, int]:
        """(wrench [6], t_ns); see the module doc for frame and sign."""
        ...

    async def zero(self) -> None:
        """Tare: the current reading becomes zero."""
        ...
