"""Config of the OpenCV camera driver (UVC/V4L2 devices and video files)."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

Positive = Annotated[float, msgspec.Meta(gt=0)]
Pixels = Annotated[int, msgspec.Meta(gt=0, le=16384)]


class OpenCVCameraConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True,
                         tag_field="driver", tag="opencv"):
    """One camera. `source`: a V4L2 index (0), a device path ("/dev/video0", a udev symlink
    such as "/dev/v4l/by-id/usb-...-video-index0"), or a video file path."""

    source: int | str = 0
    # Requested capture size and rate (None: the device's/file's own). A device that
    # delivers another size is an error unless `resize` is set.
    width: Pixels | None = None
    height: Pixels | None = None
    fps: Positive | None = None
    resize: bool = False
    # Manual exposure in the backend's units (V4L2: exposure_absolute, 100 us steps);
    # None leaves the device's auto exposure on.
    exposure: float | None = None
    fourcc: str | None = None  # e.g. "MJPG" to get 30 fps at 640x480 over USB 2
    backend: Literal["any", "v4l2", "ffmpeg", "gstreamer"] = "any"
    # OpenCV YAML/JSON calibration (camera_matrix, distortion_coefficients, image_width,
    # image_height), as written by OpenCV's calibration tools. Frames are undistorted.
    calibration: str | None = None
    # None: keep the calibrated camera matrix (edges cropped); a number: alpha of
    # cv2.getOptimalNewCameraMatrix (0 = only valid pixels, 1 = all source pixels).
    undistort_alpha: Annotated[float, msgspec.Meta(ge=0, le=1)] | None = None
    # read() raises CameraStalled when no new frame arrives within this time; the first
    # frame after open() may take `first_frame_timeout_s` (devices start slowly).
    frame_timeout_s: Positive = 1.0
    first_frame_timeout_s: Positive = 3.0
    # Video files: play at the file's frame rate (like a live camera) and loop at the end.
    real_time: bool = True
    loop: bool = False

    def __post_init__(self) -> None:
        if (self.width is None) != (self.height is None):
            raise ValueError("give both width and height, or neither")
        if self.resize and self.width is None:
            raise ValueError("resize needs width and height")
        if self.fourcc is not None and len(self.fourcc) != 4:
            raise ValueError(f"fourcc must have 4 characters, got {self.fourcc!r}")
        if isinstance(self.source, str) and not self.source:
            raise ValueError("source is empty")
