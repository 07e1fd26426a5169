"""Universal Robots (CB3, e-Series) through ur-rtde: camera-frame velocity behind `Arm`.

ur-rtde uploads a control script to the robot and sets its targets over RTDE; `speedL`
takes the TCP's twist in base axes (linear at the TCP, angular), held until the next call.
The same conversion as the Franka's (`camera_twist_to_base`) turns the camera-frame command
into it; the TCP offset is zeroed at connect so the TCP is the flange and the camera
extrinsics apply directly. ur-rtde's watchdog (kicked by every command and stop) makes the
script stop the arm if robotap goes silent.

Faults: the safety mode (protective stop, e-stop, safeguard stop, ...), a lost RTDE link,
or a control script that stopped are `ArmFault`s (`faults.py`), latched as for the Franka.
Teaching: `set_teaching(True)` puts the arm in freedrive (teachMode).
"""

from __future__ import annotations

import time
from typing import Any, Protocol

import numpy as np

from robotap.drivers.errors import ArmFault
from robotap.drivers.frames import transform
from robotap.drivers.state_watch import FrozenStateWatch
from robotap.drivers.ur.config import URConfig
from robotap.drivers.ur.faults import safety_fault, ur_fault
from robotap.drivers.velocity_arm import VelocityArm


def rotation_vector_to_matrix(rv: np.ndarray) -> np.ndarray:
    """UR's axis-angle rotation vector [3] (rad) -> rotation [3, 3] (Rodrigues)."""
    rv = np.asarray(rv, dtype=float)
    angle = float(np.linalg.norm(rv))
    if angle < 1e-12:
        return np.eye(3)
    k = rv / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def pose_to_matrix(pose: list[float]) -> np.ndarray:
    """UR pose [x, y, z, rx, ry, rz] (m, axis-angle) -> T_base_tcp [4, 4]."""
    p = np.asarray(pose, dtype=float)
    if p.shape != (6,):
        raise ValueError(f"UR pose must have 6 entries, got {p.shape}")
    return transform(rotation_vector_to_matrix(p[3:]), p[:3])


class URBackend(Protocol):
    def connect(self, config: URConfig) -> None: ...
    def tool_pose(self) -> np.ndarray: ...  # T_base_tcp [4, 4]
    def tool_twist(self) -> np.ndarray: ...  # [6] measured TCP speed, base axes
    def send_velocity(self, twist_base: np.ndarray) -> None: ...
    def stop(self) -> None: ...
    def poll(self) -> None: ...  # raises ArmFault if the robot cannot move
    def set_teaching(self, enabled: bool) -> None: ...
    def close(self) -> None: ...


class RtdeBackend:
    """`URBackend` on ur-rtde (imported lazily: the `ur` extra)."""

    def __init__(self) -> None:
        self.control: Any = None
        self.receive: Any = None
        self.config: URConfig | None = None
        self.watch: FrozenStateWatch | None = None

    def connect(self, config: URConfig) -> None:
        try:
            import rtde_control
            import rtde_receive
        except ImportError as e:
            raise ImportError("the UR driver needs ur-rtde: python3 tasks.py setup --extras ur (from the robotap checkout)") from e
        self.config = config
        self.watch = FrozenStateWatch(config.state_timeout_s)
        self.receive = rtde_receive.RTDEReceiveInterface(config.host, config.frequency)
        self.control = rtde_control.RTDEControlInterface(config.host, config.frequency)
        self.control.setWatchdog(config.watchdog_hz)
        if config.tcp_at_flange:
            self.control.setTcp([0.0] * 6)

    def tool_pose(self) -> np.ndarray:
        return pose_to_matrix(self.receive.getActualTCPPose())

    def tool_twist(self) -> np.ndarray:
        return np.asarray(self.receive.getActualTCPSpeed(), dtype=float)

    def send_velocity(self, twist_base: np.ndarray) -> None:
        assert self.config is not None
        self.control.kickWatchdog()
        if not self.control.speedL([float(x) for x in twist_base], self.config.acceleration, 0.0):
            raise RuntimeError("speedL refused by the control script")

    def stop(self) -> None:
        assert self.config is not None
        self.control.kickWatchdog()
        self.control.speedStop(self.config.stop_deceleration)

    def poll(self) -> None:
        if not (self.receive.isConnected() and self.control.isConnected()):
            raise RuntimeError("RTDE connection lost")
        assert self.watch is not None
        robot_ms = int(round(self.receive.getTimestamp() * 1000))
        stuck = self.watch.frozen_for(robot_ms, time.monotonic())
        if stuck is not None:
            raise ArmFault("ur", f"RTDE data frozen for {stuck:.2f} s (controller clock at "
                           f"{robot_ms} ms): link down?", "communication", False)
        fault = safety_fault(int(self.receive.getSafetyMode()), self.config.host
                             if self.config else "ur")
        if fault is not None:
            raise fault
        if not self.control.isProgramRunning():
            raise RuntimeError("the control script is not running (stopped on the pendant, "
                               "or the watchdog expired)")

    def set_teaching(self, enabled: bool) -> None:
        ok = self.control.teachMode() if enabled else self.control.endTeachMode()
        if not ok:
            raise RuntimeError(f"{'teachMode' if enabled else 'endTeachMode'} refused")

    def close(self) -> None:
        if self.control is not None:
            self.control.stopScript()
            self.control.disconnect()
        if self.receive is not None:
            self.receive.disconnect()


class URArm(VelocityArm):
    """The `Arm` protocol on a UR. `async with URArm(cfg) as arm:`."""

    teaching_name = "teaching (freedrive) mode"

    def __init__(self, config: URConfig, backend: URBackend | None = None,
                 call_timeout_s: float = 1.0) -> None:
        super().__init__(config, backend if backend is not None else RtdeBackend(),
                         f"ur at {config.host}", call_timeout_s, "ur")
        self.t_tool_cam = config.camera.matrix()  # TCP = flange (tcp_at_flange)

    async def _connect(self) -> None:
        await self._call(lambda: self.backend.connect(self.config), "connect")

    async def stop(self) -> None:
        if self.fault is not None or not self._worker.running:
            return
        await self._call(self.backend.stop, "stop")

    async def set_teaching(self, enabled: bool) -> None:
        """Freedrive for kinesthetic demos (`read()` keeps working); commands refused."""
        if enabled == self.teaching:
            return
        if enabled:
            await self.stop()
        await self._call(lambda: self.backend.set_teaching(enabled), "teach mode")
        self.teaching = enabled

    async def release(self) -> None:
        """Clear the latched fault after the robot was unlocked on the pendant; raises the
        new fault if it still cannot move."""
        self.fault = None
        await self._call(self.backend.poll, "poll")

    def _send_base(self, twist_base: np.ndarray) -> None:
        self.backend.send_velocity(twist_base)

    def _fault_from(self, error: BaseException) -> ArmFault:
        return ur_fault(error, self.device)
