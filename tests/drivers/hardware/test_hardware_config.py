"""The [devices] configs decode, reject mistakes with the field path and file, and open the
configured drivers (Robotiq emulators, a generated video) in order."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from robotap.config_loader import ConfigError
from robotap.drivers.basler.config import BaslerCameraConfig
from robotap.drivers.franka.config import FrankaConfig
from robotap.drivers.hardware import open_hardware
from robotap.drivers.hardware_config import HardwareConfig, load_hardware_config
from robotap.drivers.opencv.config import OpenCVCameraConfig
from robotap.drivers.robotiq.config import FT300Config, RobotiqGripperConfig
from robotap.drivers.ur.config import URConfig

REPO = Path(__file__).resolve().parents[3]


def test_shipped_configs_decode() -> None:
    franka = load_hardware_config(REPO / "configs/franka_robotiq.toml")
    assert isinstance(franka.arm, FrankaConfig) and isinstance(franka.camera, BaslerCameraConfig)
    assert franka.arm.camera.translation == [0.0, -0.075, 0.045]
    assert franka.gripper is not None and franka.gripper.port == "/dev/robotiq_gripper"
    assert franka.ft is not None and franka.ft.mode == "stream"
    ur = load_hardware_config(REPO / "configs/ur_robotiq.toml")
    assert isinstance(ur.arm, URConfig) and isinstance(ur.camera, OpenCVCameraConfig)


def test_mistakes_name_the_field_and_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[devices]\nbackend = "hardware"\n[devices.arm]\ndriver = "kuka"\n')
    with pytest.raises(ConfigError, match=r"bad.toml: \$.devices.arm.driver"):
        load_hardware_config(bad)
    bad.write_text('[devices]\nbackend = "hardware"\n[devices.gripper]\ndriver = '
                   '"robotiq_2f85"\nbaud = 9600\n')
    with pytest.raises(ConfigError, match="unknown field `baud`"):
        load_hardware_config(bad)
    bad.write_text('[devices]\nbackend = "hardware"\n[devices.arm]\ndriver = "franka"\n'
                   '[devices.arm.camera]\nquaternion_wxyz = [1.0, 1.0, 0.0, 0.0]\n')
    with pytest.raises(ConfigError, match="not a unit quaternion"):
        load_hardware_config(bad)
    with pytest.raises(ValueError, match="both on /dev/ttyUSB0"):
        HardwareConfig(gripper=RobotiqGripperConfig(port="/dev/ttyUSB0"),
                       ft=FT300Config(port="/dev/ttyUSB0"))


async def test_open_hardware_connects_the_configured_devices(tmp_path: Path) -> None:
    pytest.importorskip("pymodbus")
    pytest.importorskip("serial")
    from robotap.drivers.robotiq.emulator import FT300Emulator, Gripper2F85Emulator

    video = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (64, 48))
    for i in range(10):
        writer.write(np.full((48, 64, 3), 10 * i, np.uint8))
    writer.release()
    with Gripper2F85Emulator() as grip, FT300Emulator() as ft:
        text = f"""
[devices]
backend = "hardware"
[devices.camera]
driver = "opencv"
source = "{video}"
[devices.gripper]
driver = "robotiq_2f85"
port = "{grip.port}"
timeout_s = 1.0
retries = 1
[devices.ft]
driver = "robotiq_ft300"
port = "{ft.port}"
timeout_s = 1.0
retries = 1
stale_after_s = 0.3
"""
        (tmp_path / "hw.toml").write_text(text)
        cfg = load_hardware_config(tmp_path / "hw.toml")
        async with open_hardware(cfg) as devices:
            assert devices.arm is None
            assert (await devices.camera.read()).image.shape == (48, 64, 3)
            assert grip.activations == 1 and await devices.gripper.opening() == 1.0
            wrench, _ = await devices.ft.read()
            assert wrench.shape == (6,)
            assert ft.streaming
        deadline = time.monotonic() + 1.0
        while ft.streaming:  # closing sent the sensor its stop burst
            assert time.monotonic() < deadline, "FT 300 still streaming after close"
            await asyncio.sleep(0.01)
