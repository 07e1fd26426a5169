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

import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from robotap.drivers.errors import ArmFault
from robotap.drivers.frames import invert
from robotap.drivers.franka.config import FrankaConfig
from robotap.drivers.franka.faults import arm_fault
from robotap.drivers.state_watch import FrozenStateWatch
from robotap.drivers.velocity_arm import VelocityArm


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


class FrankaArm(VelocityArm):
    """The `Arm` protocol on a Franka. `async with FrankaArm(cfg) as arm:`."""

    def __init__(self, config: FrankaConfig, backend: FrankaBackend | None = None,
                 call_timeout_s: float = 2.0, *, inline: bool = False,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        """inline, clock_ns: for a simulated backend (`VelocityArm`)."""
        super().__init__(config, backend if backend is not None else FrankyBackend(),
                         f"franka at {config.host}", call_timeout_s, "franka", inline=inline,
                         clock_ns=clock_ns)
        self.t_flange_cam = config.camera.matrix()
        # max_linear_speed, max_angular_speed: after connect() also <= the robot's.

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

    async def stop(self) -> None:
        if self.fault is not None or not self._worker.running:
            return  # a faulted robot has stopped itself; nothing to send
        await self._call(lambda: self._send(np.zeros(6)), "stop")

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

    def _send_base(self, twist_base: np.ndarray) -> None:
        self.backend.send_velocity(twist_base, self.config.hold_s)

    def _fault_from(self, error: BaseException) -> ArmFault:
        return arm_fault(error, self.device)
