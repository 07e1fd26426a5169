"""Basler camera backend (pypylon, the `basler` extra): `BaslerCamera`."""

from robotap.drivers.basler.camera import BaslerCamera, list_basler_cameras
from robotap.drivers.basler.config import BaslerCameraConfig

__all__ = ["BaslerCamera", "BaslerCameraConfig", "list_basler_cameras"]
