"""Opening the configured hardware (`open_hardware`): the device code and SDKs load here, on
use, never when a config is read (`robotap.drivers.hardware_config` holds the structs)."""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any

from robotap.drivers.franka.config import FrankaConfig
from robotap.drivers.hardware_config import ArmConfig, CameraConfig, HardwareConfig
from robotap.drivers.opencv.config import OpenCVCameraConfig
from robotap.drivers.protocols import Arm, Camera, ForceTorque, Gripper


@dataclass
class HardwareDevices:
    camera: Camera | None = None
    arm: Arm | None = None
    gripper: Gripper | None = None
    ft: ForceTorque | None = None


def make_camera(cfg: CameraConfig) -> Any:
    if isinstance(cfg, OpenCVCameraConfig):
        from robotap.drivers.opencv.camera import OpenCVCamera
        return OpenCVCamera(cfg)
    from robotap.drivers.basler.camera import BaslerCamera
    return BaslerCamera(cfg)


def make_arm(cfg: ArmConfig) -> Any:
    if isinstance(cfg, FrankaConfig):
        from robotap.drivers.franka.arm import FrankaArm
        return FrankaArm(cfg)
    from robotap.drivers.ur.arm import URArm
    return URArm(cfg)


@contextlib.asynccontextmanager
async def open_hardware(cfg: HardwareConfig) -> AsyncIterator[HardwareDevices]:
    """Connect every configured device (sensors first, the arm last); on exit, or if one
    fails to connect, close those already open in reverse order."""
    devices = HardwareDevices()
    async with contextlib.AsyncExitStack() as stack:
        if cfg.ft is not None:
            from robotap.drivers.robotiq.ft300 import RobotiqFT300
            devices.ft = await stack.enter_async_context(RobotiqFT300(cfg.ft))
        if cfg.gripper is not None:
            from robotap.drivers.robotiq.gripper import RobotiqGripper
            devices.gripper = await stack.enter_async_context(RobotiqGripper(cfg.gripper))
        if cfg.camera is not None:
            devices.camera = await stack.enter_async_context(make_camera(cfg.camera))
        if cfg.arm is not None:
            devices.arm = await stack.enter_async_context(make_arm(cfg.arm))
        yield devices
