"""What every velocity-controlled arm driver shares (Franka, UR): the binding's worker thread,
the fault latch, the teaching guard, the speed limits and the camera-frame conversions.

A backend subclass says how to connect (`_connect`), how to send a base-frame twist
(`_send_base`), how to stop, and how its binding's errors read (`_fault_from`); the rest is
here, once. Every binding call runs on one worker thread, never on the event loop
(`binding_worker.BindingWorker`). A fault found by any call is raised by it and stays
latched: `command_velocity` refuses motion until the backend's own recovery clears it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from robotap.drivers.binding_worker import BindingFailure, BindingWorker
from robotap.drivers.errors import ArmFault
from robotap.drivers.frames import (
    base_twist_to_camera,
    camera_twist_to_base,
    expand_twist,
    limit_twist,
    matrix_to_quat,
)
from robotap.drivers.protocols import ArmState

log = logging.getLogger(__name__)
T = TypeVar("T")


class VelocityArm:
    """The `Arm` protocol's plumbing; `async with Subclass(cfg) as arm:`.

    config: the backend's config (`dof`, `max_linear_speed`, `max_angular_speed`);
    backend: its binding adapter (`poll`, `tool_pose`, `tool_twist`, `close`);
    teaching_name: how the backend calls its hand-guiding mode, for the guard's error;
    inline: run the binding's calls on the loop (a simulated binding, `BindingWorker`);
    clock_ns: the time `read()` stamps states with (a simulated arm's: the sim clock)."""

    teaching_name = "teaching mode"

    def __init__(self, config: Any, backend: Any, device: str, call_timeout_s: float,
                 thread_name: str, inline: bool = False,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.config = config
        self.dof = config.dof
        self.device = device
        self.backend = backend
        self._worker = BindingWorker(device, call_timeout_s, thread_name, inline=inline)
        self._clock_ns = clock_ns
        self.t_tool_cam: np.ndarray | None = None  # set by the subclass or its _connect
        self.max_linear_speed = config.max_linear_speed  # m/s
        self.max_angular_speed = config.max_angular_speed  # rad/s
        self.fault: ArmFault | None = None
        self.teaching = False
        self.commands = 0
        self.clipped = 0

    async def __aenter__(self):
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
            raise ArmFault(self.device, f"velocity command while in {self.teaching_name}",
                           "robot_mode", True)
        twist, scale = limit_twist(expand_twist(velocity, self.dof), self.max_linear_speed,
                                   self.max_angular_speed)
        if scale < 1.0:
            self.clipped += 1
        await self._call(lambda: self._send(twist), "command velocity")
        self.commands += 1

    async def stop(self) -> None:
        raise NotImplementedError

    async def read(self) -> ArmState:
        t_ns, t_base_tool, tool_twist = await self._call(self._read_state, "read state")
        t_tool_cam = self._tool_cam()
        t_base_cam = t_base_tool @ t_tool_cam
        velocity = base_twist_to_camera(tool_twist, t_base_tool[:3, :3], t_tool_cam)
        return ArmState(t_base_cam[:3, 3].copy(), matrix_to_quat(t_base_cam[:3, :3]),
                        velocity, t_ns)

    # -- the backend's part ---------------------------------------------------------------
    async def _connect(self) -> None:
        raise NotImplementedError

    def _send_base(self, twist_base: np.ndarray) -> None:
        """On the worker: send the tool point's twist in base-parallel axes."""
        raise NotImplementedError

    def _fault_from(self, error: BaseException) -> ArmFault:
        """The binding's exception as an `ArmFault` with the robot's own reason."""
        raise NotImplementedError

    # -- worker thread --------------------------------------------------------------------
    def _tool_cam(self) -> np.ndarray:
        if self.t_tool_cam is None:
            raise ArmFault(self.device, "not connected (call connect() first)", "connection")
        return self.t_tool_cam

    def _send(self, twist_cam: np.ndarray) -> None:
        self.backend.poll()
        r_base_tool = self.backend.tool_pose()[:3, :3]
        self._send_base(camera_twist_to_base(twist_cam, r_base_tool, self._tool_cam()))

    def _read_state(self) -> tuple[int, np.ndarray, np.ndarray]:
        self.backend.poll()
        return self._clock_ns(), self.backend.tool_pose(), self.backend.tool_twist()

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
        fault = self._fault_from(error)
        if latch:
            self.fault = fault
            log.error("%s", fault)
        raise fault from (error if error is not fault else None)
