"""Universal Robots backend through ur-rtde (speedL): `URArm`."""

from __future__ import annotations

from typing import Any

from robotap.drivers.ur.config import URConfig

__all__ = ["RtdeBackend", "URArm", "URConfig"]
_HEAVY = {"RtdeBackend": "robotap.drivers.ur.arm", "URArm": "robotap.drivers.ur.arm"}


def __getattr__(name: str) -> Any:
    # The device code (and its SDK) loads on first use; the config does not need it.
    if name in _HEAVY:
        import importlib

        return getattr(importlib.import_module(_HEAVY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
