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

import logging
import time
from collections.abc import Callable
from typing import Any, Protocol, TypeVar

import numpy as np

from robotap.drivers.errors import ArmFault
from robotap.drivers.franka.faults import FrozenStateWatch
from robotap.drivers.franka.frames import (
    base_twist_to_camera,
    camera_twist_to_base,
    expand_twist,
    limit_twist,
    matrix_to_quat,
    transform,
)
from robotap.drivers.franka.worker import BindingFailure, BindingWorker
from robotap.drivers.protocols import ArmState
from robotap.drivers.ur.config import URConfig
from robotap.drivers.ur.faults import safety_fault, ur_fault

log = logging.getLogger(__name__)
T = TypeVar("T")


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


class URArm:
    """The `Arm` protocol on a UR. `async with URArm(cfg) as arm:`."""

    def __init__(self, config: URConfig, backend: URBackend | None = None,
                 call_timeout_s: float = 1.0) -> None:
        self.config = config
        self.dof = config.dof
        self.device = f"ur at {config.host}"
        self.backend = backend if backend is not None else RtdeBackend()
        self.t_tool_cam = config.camera.matrix()  # TCP = flange (tcp_at_flange)
        self.fault: ArmFault | None = None
        self.teaching = False
        self.commands = 0
        self.clipped = 0
        self._worker = BindingWorker(self.device, call_timeout_s, "ur")

    async def __aenter__(self) -> URArm:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.disconnect()

    async def connect(self) -> None:
        self.fault = None
        self._worker.start()
        try:
            await self._call(lambda: self.backend.connect(self.config), "connect")
        except BaseException:
            await self._worker.close()
            raise

    async def disconnect(self) -> None:
        if not self._worker.running:
            return
        try:
            if self.fault is None and not self.teaching:
                await self.stop()
        finally:
            await self._worker.close(self.backend.close)

    async def command_velocity(self, velocity: np.ndarray) -> None:
        if self.fault is not None:
            raise self.fault
        if self.teaching:
            raise ArmFault(self.device, "velocity command while in teaching (freedrive) mode",
                           "robot_mode", True)
        twist, scale = limit_twist(expand_twist(velocity, self.dof),
                                   self.config.max_linear_speed, self.config.max_angular_speed)
        if scale < 1.0:
            self.clipped += 1
        await self._call(lambda: self._send(twist), "command velocity")
        self.commands += 1

    async def stop(self) -> None:
        if self.fault is not None or not self._worker.running:
            return
        await self._call(self.backend.stop, "stop")

    async def read(self) -> ArmState:
        t_ns, t_base_tool, tool_twist = await self._call(self._read_state, "read state")
        t_base_cam = t_base_tool @ self.t_tool_cam
        velocity = base_twist_to_camera(tool_twist, t_base_tool[:3, :3], self.t_tool_cam)
        return ArmState(t_base_cam[:3, 3].copy(), matrix_to_quat(t_base_cam[:3, :3]),
                        velocity, t_ns)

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

    def _send(self, twist_cam: np.ndarray) -> None:
        self.backend.poll()
        twist_base = camera_twist_to_base(twist_cam, self.backend.tool_pose()[:3, :3],
                                          self.t_tool_cam)
        self.backend.send_velocity(twist_base)

    def _read_state(self) -> tuple[int, np.ndarray, np.ndarray]:
        self.backend.poll()
        return time.monotonic_ns(), self.backend.tool_pose(), self.backend.tool_twist()

    async def _call(self, fn: Callable[[], T], what: str) -> T:
        try:
            result = await self._worker.call(fn, what)
        except ArmFault as fault:
            self.fault = fault
            raise
        if not isinstance(result, BindingFailure):
            return result
        error = result.error
        if isinstance(error, ValueError | TypeError):
            raise error
        fault = ur_fault(error, self.device)
        self.fault = fault
        log.error("%s", fault)
        raise fault from (error if error is not fault else None)
