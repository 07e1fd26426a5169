"""Basler cameras through pypylon (the `basler` extra) behind the `Camera` protocol.

A grab thread runs pylon's LatestImageOnly strategy (the camera keeps one buffer: the newest
image, never a queue), converts to RGB, undistorts if calibrated, and hands frames to
`read()` through the same latest-frame hand-over as the OpenCV driver: `read()` returns a
new frame or raises `CameraStalled` after `frame_timeout_s`, and an unplugged camera is
`DeviceDisconnected`. Timestamps are the monotonic time the frame was retrieved (the
camera's own tick counter is not on the runtime clock).

Tested against pylon's camera emulation (`PYLON_CAMEMU=1`, a virtual "Basler Emulation"
device); exposure, fps and pixel formats use the standard SFNC feature names, with the
older "...Abs" names as fallback (GigE models).
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from typing import Any

import cv2
import numpy as np

from robotap.drivers.basler.config import BaslerCameraConfig
from robotap.drivers.errors import DeviceDisconnected
from robotap.drivers.latest_frame import LatestFrameCamera
from robotap.drivers.opencv.calibration import load_calibration, undistort_maps
from robotap.drivers.protocols import Frame

log = logging.getLogger(__name__)

# OpenCV names a Bayer pattern by its second row, pylon by its first: pylon's BayerRG8
# (R G / G B) is cv2's BayerBG.
_PYLON_TO_CV = {"BayerRG8": cv2.COLOR_BayerBG2RGB, "BayerGR8": cv2.COLOR_BayerGB2RGB,
                "BayerGB8": cv2.COLOR_BayerGR2RGB, "BayerBG8": cv2.COLOR_BayerRG2RGB}


def _pylon() -> Any:
    try:
        from pypylon import pylon
    except ImportError as e:
        raise ImportError("the Basler driver needs pypylon: python3 tasks.py setup --extras basler (from the robotap checkout)") from e
    return pylon


def list_basler_cameras() -> list[dict[str, str]]:
    """Connected Basler cameras: model, serial, device class (empty without pypylon)."""
    try:
        pylon = _pylon()
    except ImportError:
        return []
    return [{"model": d.GetModelName(), "serial": d.GetSerialNumber(),
             "class": d.GetDeviceClass(), "name": d.GetFriendlyName()}
            for d in pylon.TlFactory.GetInstance().EnumerateDevices()]


class BaslerCamera(LatestFrameCamera):
    """The `Camera` protocol on a Basler camera. `async with BaslerCamera(cfg) as cam:`."""

    def __init__(self, config: BaslerCameraConfig) -> None:
        super().__init__(config, f"basler camera {config.serial or '(first found)'}")
        self.width, self.height = config.width, config.height
        self.camera_matrix: np.ndarray | None = None
        self._cam: Any = None
        self._maps: tuple[np.ndarray, np.ndarray] | None = None
        self.failed_grabs = 0

    async def __aenter__(self) -> BaslerCamera:
        await asyncio.to_thread(self.open)  # opening a device can take a second
        return self

    async def __aexit__(self, *exc: object) -> None:
        await asyncio.to_thread(self.close)

    def open(self) -> None:
        pylon = _pylon()
        cfg = self.config
        factory = pylon.TlFactory.GetInstance()
        devices = factory.EnumerateDevices()
        chosen = [d for d in devices if cfg.serial is None or d.GetSerialNumber() == cfg.serial]
        if not chosen:
            found = ", ".join(f"{d.GetModelName()} {d.GetSerialNumber()}" for d in devices)
            raise DeviceDisconnected(self.device, f"not found (connected: {found or 'none'})")
        cam = pylon.InstantCamera(factory.CreateDevice(chosen[0]))
        self.device = f"basler {chosen[0].GetModelName()} {chosen[0].GetSerialNumber()}"
        self._latest.device = self.device
        try:
            cam.Open()
            self._configure(cam)
        except Exception as e:
            if cam.IsOpen():
                cam.Close()
            if isinstance(e, ValueError):
                raise
            raise DeviceDisconnected(self.device, f"cannot configure: {e}") from e
        if cfg.calibration is not None:
            cal = load_calibration(cfg.calibration)
            map1, map2, self.camera_matrix = undistort_maps(cal, self.width, self.height,
                                                            cfg.undistort_alpha)
            self._maps = (map1, map2)
        cam.StartGrabbing(pylon.GrabStrategy_LatestImageOnly)
        self._cam = cam
        self._running.set()
        self._thread = threading.Thread(target=self._grab, daemon=True, name=self.device)
        self._thread.start()

    def close(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._cam is not None:
            cam, self._cam = self._cam, None
            try:
                cam.StopGrabbing()
                cam.Close()
            except Exception as e:  # an unplugged camera cannot be closed cleanly
                log.debug("%s: close: %s", self.device, e)

    # -- set-up ---------------------------------------------------------------------------
    def _configure(self, cam: Any) -> None:
        cfg = self.config
        nodes = cam.GetNodeMap()
        if cfg.binning > 1:
            _set(nodes, ("BinningHorizontal",), cfg.binning, self.device)
            _set(nodes, ("BinningVertical",), cfg.binning, self.device)
        max_w, max_h = cam.WidthMax.Value, cam.HeightMax.Value
        if cfg.width > max_w or cfg.height > max_h:
            raise ValueError(f"{self.device}: {cfg.width}x{cfg.height} exceeds the sensor's "
                             f"{max_w}x{max_h} (at binning {cfg.binning})")
        cam.OffsetX.Value = 0
        cam.OffsetY.Value = 0
        cam.Width.Value = cfg.width
        cam.Height.Value = cfg.height
        _set_centred_offset(cam, "OffsetX", (max_w - cfg.width) // 2)
        _set_centred_offset(cam, "OffsetY", (max_h - cfg.height) // 2)
        formats = list(cam.PixelFormat.Symbolics)
        wanted = [cfg.pixel_format, cfg.pixel_format + "Packed"]  # GigE/emulation names
        name = next((f for f in wanted if f in formats), None)
        if name is None:
            raise ValueError(f"{self.device}: pixel_format {cfg.pixel_format!r} not offered "
                             f"(offers {', '.join(formats)})")
        cam.PixelFormat.Value = name
        if cfg.fps is not None:
            _set(nodes, ("AcquisitionFrameRateEnable",), True, self.device, required=False)
            _set(nodes, ("AcquisitionFrameRate", "AcquisitionFrameRateAbs"), cfg.fps,
                 self.device)
        if cfg.exposure_us is not None:
            _set(nodes, ("ExposureAuto",), "Off", self.device, required=False)
            _set(nodes, ("ExposureTime", "ExposureTimeAbs"), cfg.exposure_us, self.device)
        else:
            _set(nodes, ("ExposureAuto",), "Continuous", self.device, required=False)
        if cfg.gain_db is not None:
            _set(nodes, ("GainAuto",), "Off", self.device, required=False)
            _set(nodes, ("Gain", "GainAbs"), cfg.gain_db, self.device)

    # -- grab thread ----------------------------------------------------------------------
    def _grab(self) -> None:
        pylon = _pylon()
        cam = self._cam
        timeout_ms = max(10, int(self.config.frame_timeout_s * 1000))
        while self._running.is_set():
            try:
                if cam.IsCameraDeviceRemoved():
                    self._latest.finish(DeviceDisconnected(self.device, "camera removed"))
                    return
                result = cam.RetrieveResult(timeout_ms, pylon.TimeoutHandling_Return)
            except Exception as e:  # pylon RuntimeException: the device went away
                self._latest.finish(DeviceDisconnected(self.device, f"grab failed: {e}"))
                return
            if result is None or not result.IsValid():
                continue  # timeout: read() reports the stall
            try:
                if not result.GrabSucceeded():
                    self.failed_grabs += 1
                    log.warning("%s: grab failed: %s", self.device, result.GetErrorDescription())
                    continue
                t_ns = time.monotonic_ns()
                image = self._convert(np.asarray(result.Array))
            finally:
                result.Release()
            self._latest.publish(Frame(image, t_ns))

    def _convert(self, raw: np.ndarray) -> np.ndarray:
        fmt = self.config.pixel_format
        if fmt == "Mono8":
            rgb = cv2.cvtColor(raw, cv2.COLOR_GRAY2RGB)
        elif fmt in _PYLON_TO_CV:
            rgb = cv2.cvtColor(raw, _PYLON_TO_CV[fmt])
        elif fmt == "BGR8":
            rgb = cv2.cvtColor(raw, cv2.COLOR_BGR2RGB)
        else:
            rgb = np.ascontiguousarray(raw)
        if self._maps is not None:
            rgb = cv2.remap(rgb, self._maps[0], self._maps[1], cv2.INTER_LINEAR)
        return rgb


def _set(nodes: Any, names: tuple[str, ...], value: object, device: str,
         required: bool = True) -> None:
    """Set the first writable feature among `names` (SFNC name first, legacy after)."""
    from pypylon import genicam

    for name in names:
        node = nodes.GetNode(name)
        if node is not None and genicam.IsWritable(node):
            try:
                node.SetValue(value) if hasattr(node, "SetValue") else setattr(node, "Value", value)
            except Exception as e:
                raise ValueError(f"{device}: {name} = {value!r} rejected: {e}") from e
            return
    if required:
        raise ValueError(f"{device}: none of {', '.join(names)} is writable on this model")


def _set_centred_offset(cam: Any, name: str, offset: int) -> None:
    node = getattr(cam, name)
    inc = max(1, int(node.Inc))
    node.Value = min(int(node.Max), offset - offset % inc)
