"""The Basler driver against pylon's camera emulation (PYLON_CAMEMU), where pypylon installs."""

from __future__ import annotations

import os

os.environ.setdefault("PYLON_CAMEMU", "1")  # before pylon enumerates its transport layers

import asyncio  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

pytest.importorskip("pypylon")

from robotap.drivers.basler import (  # noqa: E402
    BaslerCamera,
    BaslerCameraConfig,
    list_basler_cameras,
)
from robotap.drivers.errors import CameraStalled, DeviceDisconnected  # noqa: E402
from robotap.drivers.protocols import Camera  # noqa: E402

EMULATED = "0815-0000"
# pypylon's SWIG types warn on import under Python 3.11+; not ours to fix.
pytestmark = pytest.mark.filterwarnings("ignore:builtin type .* has no __module__")


@pytest.fixture(autouse=True)
def emulated_camera() -> None:
    if not any(c["serial"] == EMULATED for c in list_basler_cameras()):
        pytest.skip("pylon camera emulation not available")


async def test_emulated_camera_delivers_rgb_at_640x480() -> None:
    cfg = BaslerCameraConfig(serial=EMULATED, pixel_format="RGB8", fps=50.0, exposure_us=2000.0)
    async with BaslerCamera(cfg) as cam:
        assert isinstance(cam, Camera)
        assert "Emulation" in cam.device
        frames = [await cam.read() for _ in range(4)]
        nodes = cam._cam.GetNodeMap()
        exposure = nodes.GetNode("ExposureTime") or nodes.GetNode("ExposureTimeAbs")
        assert exposure.GetValue() == pytest.approx(2000.0)
        assert cam._cam.PixelFormat.Value.startswith("RGB8")
    for f in frames:
        assert f.image.shape == (480, 640, 3) and f.image.dtype == np.uint8
    stamps = [f.t_ns for f in frames]
    assert stamps == sorted(stamps) and len(set(stamps)) == 4
    assert np.median(np.diff(stamps)) == pytest.approx(1e9 / 50, rel=0.5)


@pytest.mark.parametrize("fmt", ["Mono8", "BayerRG8"])
async def test_other_pixel_formats_become_rgb(fmt: str) -> None:
    cfg = BaslerCameraConfig(serial=EMULATED, pixel_format=fmt, width=320, height=240)
    async with BaslerCamera(cfg) as cam:
        image = (await cam.read()).image
    assert image.shape == (240, 320, 3)
    if fmt == "Mono8":
        assert np.array_equal(image[..., 0], image[..., 2])


async def test_a_camera_that_stops_delivering_raises_within_the_timeout() -> None:
    cfg = BaslerCameraConfig(serial=EMULATED, fps=50.0, frame_timeout_s=0.3)
    async with BaslerCamera(cfg) as cam:
        await cam.read()
        cam._cam.StopGrabbing()  # acquisition stops behind the driver's back
        await asyncio.sleep(0.05)
        t0 = time.monotonic()
        with pytest.raises((CameraStalled, DeviceDisconnected)):
            for _ in range(10):
                await cam.read()
        assert time.monotonic() - t0 < 2.5


def test_unknown_serial_lists_what_is_connected() -> None:
    with pytest.raises(DeviceDisconnected, match=f"connected: .*{EMULATED}"):
        BaslerCamera(BaslerCameraConfig(serial="12345678")).open()
    with pytest.raises(ValueError, match="exceeds the sensor"):
        BaslerCamera(BaslerCameraConfig(serial=EMULATED, width=8192, height=8192)).open()
