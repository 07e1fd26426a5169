"""OpenCV camera: UVC/V4L2 devices and video files behind the `Camera` protocol.

A capture thread grabs frames as fast as the source delivers them, stamps each with the
monotonic time the grab returned (`time.monotonic_ns`, the runtime clock), converts BGR to
RGB, undistorts (precomputed remap, from the OpenCV YAML calibration) and hands the newest
to `read()` (latest-frame semantics: frames a slow reader missed are dropped, counted in
`dropped`). `read()` waits at most `frame_timeout_s` for a new frame and raises
`CameraStalled` otherwise: an unplugged or frozen camera is reported, never a silent stall.
A video file that ends (and does not loop) raises `CameraStalled` at once.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from robotap.drivers.errors import CameraStalled, DeviceDisconnected
from robotap.drivers.latest_frame import LatestFrameCamera
from robotap.drivers.opencv.calibration import load_calibration, undistort_maps
from robotap.drivers.opencv.config import OpenCVCameraConfig
from robotap.drivers.protocols import Frame

log = logging.getLogger(__name__)

_BACKENDS = {"any": cv2.CAP_ANY, "v4l2": cv2.CAP_V4L2, "ffmpeg": cv2.CAP_FFMPEG,
             "gstreamer": cv2.CAP_GSTREAMER}
_VIDEO_SUFFIXES = {".avi", ".mp4", ".mkv", ".mov", ".webm", ".m4v", ".mpg", ".mpeg"}
# A live device that returns this many failed grabs in a row is considered gone.
_MAX_FAILED_GRABS = 50


def is_video_file(source: int | str) -> bool:
    return isinstance(source, str) and Path(source).suffix.lower() in _VIDEO_SUFFIXES


class OpenCVCamera(LatestFrameCamera):
    """The `Camera` protocol on cv2.VideoCapture. `async with OpenCVCamera(cfg) as cam:`;
    `open()`/`close()` for explicit control. `width`/`height` are the delivered size."""

    def __init__(self, config: OpenCVCameraConfig) -> None:
        super().__init__(config, f"opencv camera {config.source!r}")
        self.is_file = is_video_file(config.source)
        self.width = config.width or 0
        self.height = config.height or 0
        self.fps = 0.0
        self.camera_matrix: np.ndarray | None = None  # after undistortion, if calibrated
        self._cap: cv2.VideoCapture | None = None
        self._maps: tuple[np.ndarray, np.ndarray] | None = None

    async def __aenter__(self) -> OpenCVCamera:
        await asyncio.to_thread(self.open)  # opening a device can take a second
        return self

    async def __aexit__(self, *exc: object) -> None:
        await asyncio.to_thread(self.close)

    @property
    def captured(self) -> int:
        return self._latest.published

    # -- life cycle -----------------------------------------------------------------------
    def open(self) -> None:
        """Open the source, apply the settings, check the delivered size, start capturing.
        Blocking (a V4L2 device may take a second to open): `async with` runs it in a
        thread."""
        cfg = self.config
        if self.is_file and not Path(str(cfg.source)).is_file():
            raise DeviceDisconnected(self.device, "video file does not exist")
        cap = cv2.VideoCapture(cfg.source, _BACKENDS[cfg.backend])
        if not cap.isOpened():
            raise DeviceDisconnected(self.device, "cannot open (unplugged? in use by another "
                                     "process? permissions: group video; try "
                                     "robotap-find-cameras)")
        if not self.is_file:
            self._apply_settings(cap)
        got_w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        got_h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.fps = float(cfg.fps or cap.get(cv2.CAP_PROP_FPS) or 30.0)
        if cfg.width is not None and (got_w, got_h) != (cfg.width, cfg.height) and \
                not cfg.resize:
            cap.release()
            raise ValueError(f"{self.device}: delivers {got_w}x{got_h}, config asks for "
                             f"{cfg.width}x{cfg.height} (set resize = true to scale)")
        self.width, self.height = (cfg.width, cfg.height) if cfg.resize else (got_w, got_h)
        if cfg.calibration is not None:
            cal = load_calibration(cfg.calibration)
            map1, map2, self.camera_matrix = undistort_maps(cal, self.width, self.height,
                                                            cfg.undistort_alpha)
            self._maps = (map1, map2)
        self._cap = cap
        self._running.set()
        self._thread = threading.Thread(target=self._capture, daemon=True,
                                        name=f"camera-{cfg.source}")
        self._thread.start()

    def close(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            if self._thread.is_alive():
                log.warning("%s: capture thread still blocked in the driver", self.device)
            self._thread = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def _apply_settings(self, cap: cv2.VideoCapture) -> None:
        cfg = self.config
        if cfg.fourcc is not None:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*cfg.fourcc))
        if cfg.width is not None:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.height)
        if cfg.fps is not None and not cap.set(cv2.CAP_PROP_FPS, cfg.fps):
            log.warning("%s: the device refused fps %s", self.device, cfg.fps)
        if cfg.exposure is not None:
            # V4L2: CAP_PROP_AUTO_EXPOSURE 1 = manual, 3 = aperture priority (auto).
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)
            if not cap.set(cv2.CAP_PROP_EXPOSURE, cfg.exposure):
                log.warning("%s: the device refused exposure %s", self.device, cfg.exposure)
        # One buffered frame: the newest image, not one that waited in the driver's queue.
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)

    # -- protocol -------------------------------------------------------------------------

    # -- capture thread -------------------------------------------------------------------
    def _capture(self) -> None:
        cap = self._cap
        assert cap is not None
        period_ns = int(1e9 / self.fps) if self.is_file and self.config.real_time else 0
        next_ns = time.monotonic_ns()
        failed = 0
        while self._running.is_set():
            if period_ns:
                delay = (next_ns - time.monotonic_ns()) / 1e9
                if delay > 0:
                    time.sleep(delay)
                # Like a camera, a late file never bursts to catch up: the next frame is
                # one period after this one, not after where it should have been.
                next_ns = max(next_ns + period_ns, time.monotonic_ns() + period_ns // 2)
            ok, bgr = cap.read()
            t_ns = time.monotonic_ns()
            if not ok or bgr is None:
                if self.is_file:
                    if self.config.loop and self._latest.published:
                        cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                        continue
                    self._latest.finish(CameraStalled(self.device, "end of the video file"))
                    return
                failed += 1
                if failed >= _MAX_FAILED_GRABS:
                    self._latest.finish(DeviceDisconnected(
                        self.device, f"{failed} failed grabs in a row (unplugged?)"))
                    return
                time.sleep(0.01)
                continue
            failed = 0
            self._latest.publish(Frame(self._convert(bgr), t_ns))

    def _convert(self, bgr: np.ndarray) -> np.ndarray:
        if bgr.ndim == 2:
            rgb = cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB)
        else:
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        if rgb.shape[1] != self.width or rgb.shape[0] != self.height:
            rgb = cv2.resize(rgb, (self.width, self.height), interpolation=cv2.INTER_AREA)
        if self._maps is not None:
            rgb = cv2.remap(rgb, self._maps[0], self._maps[1], cv2.INTER_LINEAR)
        return rgb
