"""Franka Panda/FR3 backend through franky: `FrankaArm` (camera-frame velocity control)."""

from robotap.drivers.franka.arm import FrankaArm, FrankyBackend
from robotap.drivers.franka.config import FrankaConfig
from robotap.drivers.franka.frames import Extrinsics

__all__ = ["Extrinsics", "FrankaArm", "FrankaConfig", "FrankyBackend"]
