"""OpenCV camera backend (UVC/V4L2 devices, video files): `OpenCVCamera`."""

from __future__ import annotations

from typing import Any

from robotap.drivers.opencv.config import OpenCVCameraConfig

__all__ = ["OpenCVCamera", "OpenCVCameraConfig"]
_HEAVY = {"OpenCVCamera": "robotap.drivers.opencv.camera"}


def __getattr__(name: str) -> Any:
    # The device code (and its SDK) loads on first use; the config does not need it.
    if name in _HEAVY:
        import importlib

        return getattr(importlib.import_module(_HEAVY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
