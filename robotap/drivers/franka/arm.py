"""Franka Panda/FR3: end-effector (camera-frame) velocity control behind the `Arm` protocol.

Binding: franky (`pip install franky-control`), not pylibfranka. franky runs libfranka's
1 kHz control loop in its own C++ thread and takes a new Cartesian velocity target at any
time from Python (`robot.move(motion, asynchronous=True)` preempts the running motion
seamlessly), with a jerk-limited trajectory generator (Ruckig) that keeps every command
within the robot's velocity/acceleration/jerk limits. pylibfranka exposes the raw 1 kHz
callback: the real-time loop would run in Python, under the GIL, next to JAX and asyncio,
and every missed millisecond is a communication_constraints_violation. franky also ships
manylinux wheels with libfranka inside, and a libfranka-protocol simulator (franky-sim)
exists to test against.

Threads: every binding call runs on one worker thread owned by `FrankaArm` (never on the
event loop), bounded by `call_timeout_s`; franky's real-time loop is franky's own thread.

Commands: a 10 Hz [vx, vy, vz, wz] (or 6-DoF) twist in the camera frame -> `expand_twist`
-> `limit_twist` (driver caps, and the robot's own Cartesian velocity limits times
`relative_dynamics_factor`, direction kept) -> `camera_twist_to_base` (the tool point's
twist in base-parallel axes, libfranka's O_dP_EE) -> a CartesianVelocityMotion held for
`hold_s`: if commands stop coming, the robot ramps to rest by itself.

Errors: whatever franky raises (reflex, communication constraints, network, refused
command) becomes `ArmFault` with libfranka's reason (`faults.arm_fault`), is raised by the
call that finds it, and stays latched: `command_velocity` refuses motion until `recover()`.
`stop()` does not re-raise a latched fault (the robot has already stopped itself).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any, Protocol, TypeVar

import numpy as np

from robotap.drivers.errors import ArmFault
from robotap.drivers.franka.config import FrankaConfig
from robotap.drivers.franka.faults import FrozenStateWatch, arm_fault
from robotap.drivers.franka.frames import (
    base_twist_to_camera,
    camera_twist_to_base,
    expand_twist,
    invert,
    limit_twist,
    matrix_to_quat,
)
from robotap.drivers.franka.worker import BindingFailure, BindingWorker
from robotap.drivers.protocols import ArmState

log = logging.getLogger(__name__)
T = TypeVar("T")


class FrankaBackend(Protocol):
    """What `FrankaArm` needs from the binding (all calls blocking, on the worker thread)."""

    def connect(self, config: FrankaConfig) -> None: ...
    def flange_to_tool(self) -> np.ndarray: ...  # F_T_EE [4, 4]: the tool frame franky moves
    def velocity_limits(self) -> tuple[float, float]: ...  # robot's (m/s, rad/s) Cartesian
    def tool_pose(self) -> np.ndarray: ...  # O_T_EE [4, 4]
    def tool_twist(self) -> np.ndarray: ...  # [6] measured, base-parallel, at the tool point
    def send_velocity(self, twist_base: np.ndarray, hold_s: float) -> None: ...
    def poll(self) -> None: ...  # raises the error of a failed motion, if any
    def recover(self) -> None: ...
    def set_guiding(self, axes: list[bool], elbow: bool) -> None: ...
    def close(self) -> None: ...


class FrankyBackend:
    """`FrankaBackend` on franky (imported here, lazily: it needs the `franka` extra)."""

    def __init__(self) -> None:
        self.robot: Any = None
        self.franky: Any = None
        self.host = ""
        self.watch: FrozenStateWatch | None = None

    def connect(self, config: FrankaConfig) -> None:
        try:
            import franky
        except ImportError as e:
            raise ImportError("the Franka driver needs franky: python3 tasks.py setup --extras franka (from the robotap checkout)"
                              ) from e
        self.franky = franky
        self.host = config.host
        self.watch = FrozenStateWatch(config.state_timeout_s)
        mode = (franky.ControllerMode.CartesianImpedance
                if config.controller == "cartesian_impedance"
                else franky.ControllerMode.JointImpedance)
        realtime = (franky.RealtimeConfig.Enforce if config.realtime == "enforce"
                    else franky.RealtimeConfig.Ignore)
        self.robot = franky.Robot(
            config.host, relative_dynamics_factor=config.relative_dynamics_factor,
            default_torque_threshold=config.collision_torque_nm,
            default_force_threshold=config.collision_force_n, controller_mode=mode,
            realtime_config=realtime)
        if config.recover_on_connect:
            self.robot.recover_from_errors()
        if config.controller == "cartesian_impedance":
            self.robot.set_cartesian_impedance(list(config.cartesian_stiffness))

    def flange_to_tool(self) -> np.ndarray:
        return np.asarray(self.robot.state.F_T_EE.matrix, dtype=float)

    def velocity_limits(self) -> tuple[float, float]:
        return (float(self.robot.translation_velocity_limit.get()),
                float(self.robot.rotation_velocity_limit.get()))

    def tool_pose(self) -> np.ndarray:
        return np.asarray(self.robot.current_cartesian_state.pose.end_effector_pose.matrix,
                          dtype=float)

    def tool_twist(self) -> np.ndarray:
        twist = self.robot.current_cartesian_state.velocity.end_effector_twist
        return np.concatenate([np.asarray(twist.linear, float), np.asarray(twist.angular, float)])

    def send_velocity(self, twist_base: np.ndarray, hold_s: float) -> None:
        f = self.franky
        motion = f.CartesianVelocityMotion(
            f.RobotVelocity(f.Twist(twist_base[:3], twist_base[3:])),
            duration=f.Duration(int(round(hold_s * 1000))))
        self.robot.move(motion, asynchronous=True)

    def poll(self) -> None:
        self.robot.poll_motion()
        assert self.watch is not None
        robot_ms = int(self.robot.state.time.to_msec())
        stuck = self.watch.frozen_for(robot_ms, time.monotonic())
        if stuck is not None:
            raise ArmFault(self.host, f"robot state frozen for {stuck:.2f} s (robot clock at "
                           f"{robot_ms} ms): no data from the robot, link down?",
                           "communication", False)

    def recover(self) -> None:
        if not self.robot.recover_from_errors():
            raise ArmFault(self.host, "automatic error recovery failed",
                           "robot_mode", False)

    def set_guiding(self, axes: list[bool], elbow: bool) -> None:
        self.robot.set_guiding_mode(list(axes), elbow)

    def close(self) -> None:
        self.robot = None


class FrankaArm:
    """The `Arm` protocol on a Franka. `async with FrankaArm(cfg) as arm:`."""

    def __init__(self, config: FrankaConfig, backend: FrankaBackend | None = None,
                 call_timeout_s: float = 2.0) -> None:
        self.config = config
        self.dof = config.dof
        self.device = f"franka at {config.host}"
        self.backend = backend if backend is not None else FrankyBackend()
        self._worker = BindingWorker(self.device, call_timeout_s, "franka")
        self.t_flange_cam = config.camera.matrix()
        self.t_tool_cam: np.ndarray | None = None
        self.max_linear_speed = config.max_linear_speed  # m/s, after connect() also <= robot's
        self.max_angular_speed = config.max_angular_speed
        self.fault: ArmFault | None = None
        self.teaching = False
        self.commands = 0
        self.clipped = 0

    async def __aenter__(self) -> FrankaArm:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.disconnect()

    async def connect(self) -> None:
        self.fault = None
        self._worker.start()
        try:
            await self._connect()
        except BaseException:
            await self._worker.close()
            raise

    async def _connect(self) -> None:
        await self._call(lambda: self.backend.connect(self.config), "connect")
        f_t_tool = await self._call(self.backend.flange_to_tool, "read F_T_EE")
        # The camera in franky's tool frame (Desk's end-effector configuration sets F_T_EE).
        self.t_tool_cam = invert(f_t_tool) @ self.t_flange_cam
        # franky's trajectory generator caps velocity at the robot's limit times the dynamics
        # factor anyway; capping here as well keeps the direction and counts it.
        lin, ang = await self._call(self.backend.velocity_limits, "read limits")
        factor = self.config.relative_dynamics_factor
        self.max_linear_speed = min(self.config.max_linear_speed, lin * factor)
        self.max_angular_speed = min(self.config.max_angular_speed, ang * factor)

    async def disconnect(self) -> None:
        if not self._worker.running:
            return
        try:
            if self.fault is None and not self.teaching:
                await self.stop()
        finally:
            await self._worker.close(self.backend.close)

    # -- Arm protocol ---------------------------------------------------------------------
    async def command_velocity(self, velocity: np.ndarray) -> None:
        if self.fault is not None:
            raise self.fault
        if self.teaching:
            raise ArmFault(self.device, "velocity command while in teaching mode",
                           "robot_mode", True)
        twist = expand_twist(velocity, self.dof)
        limited, scale = limit_twist(twist, self.max_linear_speed, self.max_angular_speed)
        if scale < 1.0:
            self.clipped += 1
        await self._call(lambda: self._send(limited), "command velocity")
        self.commands += 1

    async def stop(self) -> None:
        if self.fault is not None or not self._worker.running:
            return  # a faulted robot has stopped itself; nothing to send
        await self._call(lambda: self._send(np.zeros(6)), "stop")

    async def read(self) -> ArmState:
        t_ns, t_base_tool, tool_twist = await self._call(self._read_state, "read state")
        t_tool_cam = self._tool_cam()
        t_base_cam = t_base_tool @ t_tool_cam
        velocity = base_twist_to_camera(tool_twist, t_base_tool[:3, :3], t_tool_cam)
        return ArmState(t_base_cam[:3, 3].copy(), matrix_to_quat(t_base_cam[:3, :3]),
                        velocity, t_ns)

    # -- beyond the protocol --------------------------------------------------------------
    async def set_teaching(self, enabled: bool) -> None:
        """Kinesthetic teaching (the paper's demos): stop, then free the configured axes
        for guiding by hand (hold the pilot's guiding button). `read()` keeps working, so a
        recorder logs poses at 10 Hz; velocity commands are refused until disabled."""
        if enabled and not self.teaching:
            await self.stop()
            await self._call(lambda: self.backend.set_guiding(
                list(self.config.teaching_axes), self.config.teaching_elbow), "guiding mode")
        self.teaching = enabled

    async def recover(self) -> None:
        """libfranka's automatic error recovery; clears the latched fault. Call only after a
        person has checked the robot (the protective stop's release is theirs)."""
        await self._call(self.backend.recover, "recover", latch=False)
        self.fault = None

    async def check(self) -> None:
        """Raise `ArmFault` if the running motion has failed (cheap; no command sent)."""
        if self.fault is not None:
            raise self.fault
        await self._call(self.backend.poll, "poll")

    # -- worker thread --------------------------------------------------------------------
    def _tool_cam(self) -> np.ndarray:
        if self.t_tool_cam is None:
            raise ArmFault(self.device, "not connected (call connect() first)", "connection")
        return self.t_tool_cam

    def _send(self, twist_cam: np.ndarray) -> None:
        self.backend.poll()
        r_base_tool = self.backend.tool_pose()[:3, :3]
        twist_base = camera_twist_to_base(twist_cam, r_base_tool, self._tool_cam())
        self.backend.send_velocity(twist_base, self.config.hold_s)

    def _read_state(self) -> tuple[int, np.ndarray, np.ndarray]:
        self.backend.poll()
        return time.monotonic_ns(), self.backend.tool_pose(), self.backend.tool_twist()

    async def _call(self, fn: Callable[[], T], what: str, latch: bool = True) -> T:
        try:
            result = await self._worker.call(fn, what)
        except ArmFault as fault:  # the binding hung
            if latch:
                self.fault = fault
            raise
        if not isinstance(result, BindingFailure):
            return result
        error = result.error
        if isinstance(error, ValueError | TypeError):
            raise error  # our own bad argument, not a robot fault
        fault = arm_fault(error, self.device)
        if latch:
            self.fault = fault
            log.error("%s", fault)
        raise fault from (error if error is not fault else None)
