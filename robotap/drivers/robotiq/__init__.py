"""Robotiq devices over Modbus RTU (the `robotiq` extra: pymodbus, pyserial):
`RobotiqGripper` (2F-85/2F-140) and `RobotiqFT300`; `emulator` holds pty-based device
emulators for tests and hardware-free runs."""

from __future__ import annotations

from typing import Any

from robotap.drivers.robotiq.config import FT300Config, RobotiqGripperConfig

__all__ = ["FT300Config", "RobotiqFT300", "RobotiqGripper", "RobotiqGripperConfig"]
_HEAVY = {"RobotiqFT300": "robotap.drivers.robotiq.ft300", "RobotiqGripper": "robotap.drivers.robotiq.gripper"}


def __getattr__(name: str) -> Any:
    # The device code (and its SDK) loads on first use; the config does not need it.
    if name in _HEAVY:
        import importlib

        return getattr(importlib.import_module(_HEAVY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
