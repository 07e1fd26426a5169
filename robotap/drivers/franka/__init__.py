"""Franka Panda/FR3 backend through franky: `FrankaArm` (camera-frame velocity control)."""

from __future__ import annotations

from typing import Any

from robotap.drivers.frames import Extrinsics
from robotap.drivers.franka.config import FrankaConfig

__all__ = ["Extrinsics", "FrankaArm", "FrankaConfig", "FrankyBackend"]
_HEAVY = {"FrankaArm": "robotap.drivers.franka.arm", "FrankyBackend": "robotap.drivers.franka.arm"}


def __getattr__(name: str) -> Any:
    # The device code (and its SDK) loads on first use; the config does not need it.
    if name in _HEAVY:
        import importlib

        return getattr(importlib.import_module(_HEAVY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
