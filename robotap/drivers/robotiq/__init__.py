"""Robotiq devices over Modbus RTU (the `robotiq` extra: pymodbus, pyserial):
`RobotiqGripper` (2F-85/2F-140) and `RobotiqFT300`; `emulator` holds pty-based device
emulators for tests and hardware-free runs."""

from robotap.drivers.robotiq.config import FT300Config, RobotiqGripperConfig
from robotap.drivers.robotiq.ft300 import RobotiqFT300
from robotap.drivers.robotiq.gripper import RobotiqGripper

__all__ = ["FT300Config", "RobotiqFT300", "RobotiqGripper", "RobotiqGripperConfig"]
