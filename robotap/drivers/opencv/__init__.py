"""OpenCV camera backend (UVC/V4L2 devices, video files): `OpenCVCamera`."""

from robotap.drivers.opencv.camera import OpenCVCamera
from robotap.drivers.opencv.config import OpenCVCameraConfig

__all__ = ["OpenCVCamera", "OpenCVCameraConfig"]
