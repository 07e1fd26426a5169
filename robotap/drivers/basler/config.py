"""Config of the Basler (pypylon) camera driver."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

Positive = Annotated[float, msgspec.Meta(gt=0)]
Pixels = Annotated[int, msgspec.Meta(gt=0, le=16384)]


class BaslerCameraConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True,
                         tag_field="driver", tag="basler"):
    """A Basler USB3/GigE camera (the paper: a dart daA1280-54ucm at 640 x 480)."""

    # Serial number printed on the camera (robotap-find-cameras lists them); None: the
    # first camera found.
    serial: str | None = None
    # Output size. With binning 2 a 1280 x 960 sensor gives 640 x 480 over the full field
    # of view; otherwise a centred region of interest of this size is read.
    width: Pixels = 640
    height: Pixels = 480
    binning: Annotated[int, msgspec.Meta(ge=1, le=4)] = 1
    # "RGB8" (colour models; debayered in the camera), "Bayer*8" (debayered here: less USB
    # bandwidth), or "Mono8".
    pixel_format: Literal["RGB8", "BGR8", "BayerRG8", "BayerGR8", "BayerGB8", "BayerBG8",
                          "Mono8"] = "RGB8"
    fps: Positive | None = 30.0
    # Exposure time in microseconds (None: continuous auto exposure where the model has it).
    exposure_us: Positive | None = None
    gain_db: Annotated[float, msgspec.Meta(ge=0)] | None = None
    # OpenCV YAML calibration for undistortion (see robotap/drivers/opencv/calibration.py).
    calibration: str | None = None
    undistort_alpha: Annotated[float, msgspec.Meta(ge=0, le=1)] | None = None
    # read() raises CameraStalled when no new frame arrives within this time; the first
    # frame after open() may take `first_frame_timeout_s` (devices start slowly).
    frame_timeout_s: Positive = 1.0
    first_frame_timeout_s: Positive = 3.0
