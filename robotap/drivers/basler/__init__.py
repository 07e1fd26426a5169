"""Basler camera backend (pypylon, the `basler` extra): `BaslerCamera`."""

from __future__ import annotations

from typing import Any

from robotap.drivers.basler.config import BaslerCameraConfig

__all__ = ["BaslerCamera", "BaslerCameraConfig", "list_basler_cameras"]
_HEAVY = {"BaslerCamera": "robotap.drivers.basler.camera", "list_basler_cameras": "robotap.drivers.basler.camera"}


def __getattr__(name: str) -> Any:
    # The device code (and its SDK) loads on first use; the config does not need it.
    if name in _HEAVY:
        import importlib

        return getattr(importlib.import_module(_HEAVY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
