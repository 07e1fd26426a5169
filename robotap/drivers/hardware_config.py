"""The `[devices]` table for real hardware, and the drivers it opens.

    [devices]
    backend = "hardware"
    [devices.camera]            # driver = "opencv" | "basler"  (robotap/drivers/<driver>/)
    [devices.arm]               # driver = "franka" | "ur"
    [devices.gripper]           # driver = "robotiq_2f85"
    [devices.ft]                # driver = "robotiq_ft300"

Each sub-table is the config struct that lives next to its driver, picked by its `driver`
tag; a device left out is not opened. `HardwareConfig` is itself tagged
(`backend = "hardware"`) so the runtime's devices section can be a union with the
simulator's. `open_hardware(cfg)` connects the configured drivers and closes them (in
reverse order) on exit; see configs/franka_robotiq.toml and docs/hardware.md.
"""

from __future__ import annotations

from pathlib import Path

import msgspec

from robotap.config_loader import load_config
from robotap.drivers.basler.config import BaslerCameraConfig
from robotap.drivers.franka.config import FrankaConfig
from robotap.drivers.opencv.config import OpenCVCameraConfig
from robotap.drivers.robotiq.config import FT300Config, RobotiqGripperConfig
from robotap.drivers.ur.config import URConfig

CameraConfig = OpenCVCameraConfig | BaslerCameraConfig
ArmConfig = FrankaConfig | URConfig


class HardwareConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True,
                     tag_field="backend", tag="hardware"):
    camera: CameraConfig | None = None
    arm: ArmConfig | None = None
    gripper: RobotiqGripperConfig | None = None
    ft: FT300Config | None = None

    def __post_init__(self) -> None:
        ports = [(name, dev.port) for name, dev in (("gripper", self.gripper), ("ft", self.ft))
                 if dev is not None]
        if len(ports) == 2 and ports[0][1] == ports[1][1]:
            # Different factory baud rates (115200 / 19200), and each driver owns its port.
            raise ValueError(f"gripper and ft both on {ports[0][1]}: give each its own "
                             f"USB-RS485 adapter")


class HardwareFile(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """A file holding only the `[devices]` table (configs/franka_robotiq.toml)."""

    devices: HardwareConfig = HardwareConfig()


def load_hardware_config(path: str | Path, overrides: list[str] = ()) -> HardwareConfig:
    """Decode `path`'s [devices] table; `robotap.config_loader.ConfigError` names the file
    and field of every problem."""
    return load_config(path, HardwareFile, list(overrides)).devices
