"""Robotiq 2F-85 over Modbus RTU (USB-RS485), implementing the `Gripper` protocol.

Register map (2F-85/2F-140 instruction manual, section 4 "Control", Modbus RTU):
- Robot output = gripper input, 3 registers from 0x03E8 (FC16 Preset Multiple Registers):
  byte 0 ACTION REQUEST: bit 0 rACT (activate), bit 3 rGTO (go to rPR), bit 4 rATR
  (automatic release), bit 5 rADR (release direction); bytes 1-2 reserved; byte 3 rPR
  (position request, 0x00 open .. 0xFF closed); byte 4 rSP (speed); byte 5 rFR (force).
- Robot input = gripper output, 3 registers from 0x07D0 (FC03): byte 0 GRIPPER STATUS:
  bit 0 gACT, bit 3 gGTO, bits 4-5 gSTA (0 reset, 1 activating, 3 activated), bits 6-7 gOBJ
  (0 moving, 1 contact while opening, 2 contact while closing, 3 at the requested position);
  byte 1 reserved; byte 2 FAULT STATUS: bits 0-3 gFLT, bits 4-7 kFLT (controller); byte 3
  gPR (echo of rPR); byte 4 gPO (position); byte 5 gCU (current, about 10 mA per count).
Registers hold two bytes each, the lower-numbered byte in the high half.

Widths map linearly onto position counts between `open_count` (max_width) and
`closed_count` (fingertips touching); `close()` requests 0xFF so the fingers squeeze
whatever they meet with the configured force.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass

import numpy as np

from robotap.drivers.errors import DeviceTimeout, GripperFault
from robotap.drivers.robotiq.config import RobotiqGripperConfig
from robotap.drivers.robotiq.modbus import ModbusRtuLink

OUTPUT_REGISTER = 0x03E8
INPUT_REGISTER = 0x07D0

# gFLT codes: (what it means, what to do, clears only by re-activation).
FAULTS: dict[int, tuple[str, str, bool]] = {
    0x05: ("action delayed: activation must complete before the action",
           "wait for gSTA = 3, then command again", False),
    0x07: ("the activation bit must be set before an action", "activate the gripper first",
           False),
    0x08: ("maximum operating temperature exceeded (>= 85 C)",
           "let the gripper cool below 80 C", False),
    0x09: ("no communication for at least 1 s", "check the RS-485 link and polling", False),
    0x0A: ("under minimum operating voltage", "check the 24 V supply; reset (rACT 0 -> 1)", True),
    0x0B: ("automatic release in progress", "wait, then reset (rACT 0 -> 1)", True),
    0x0C: ("internal fault", "power-cycle; contact Robotiq support if it persists", True),
    0x0D: ("activation fault", "check nothing blocks the fingers, then reset (rACT 0 -> 1)",
           True),
    0x0E: ("overcurrent triggered", "free the fingers, then reset (rACT 0 -> 1)", True),
    0x0F: ("automatic release completed", "reset (rACT 0 -> 1)", True),
}

OBJ_MOVING, OBJ_CONTACT_OPENING, OBJ_CONTACT_CLOSING, OBJ_AT_REQUEST = 0, 1, 2, 3


@dataclass(frozen=True)
class GripperStatus:
    """Decoded input registers."""

    activated: bool  # gACT
    go_to: bool  # gGTO
    state: int  # gSTA: 0 reset, 1 activating, 3 activated
    object: int  # gOBJ, see OBJ_*
    fault: int  # gFLT
    controller_fault: int  # kFLT
    requested: int  # gPR, counts
    position: int  # gPO, counts
    current: int  # gCU, ~10 mA per count

    @property
    def ready(self) -> bool:
        return self.activated and self.state == 3


def encode_request(activate: bool, go_to: bool, position: int, speed: int, force: int
                   ) -> list[int]:
    """The three output registers for one request (counts 0-255)."""
    for name, value in (("position", position), ("speed", speed), ("force", force)):
        if not 0 <= value <= 255:
            raise ValueError(f"{name} {value} outside 0..255")
    action = int(activate) | (int(go_to) << 3)
    return [action << 8, position & 0xFF, (speed << 8) | force]


def decode_status(registers: list[int]) -> GripperStatus:
    """Three input registers from 0x07D0 -> `GripperStatus`."""
    if len(registers) != 3:
        raise ValueError(f"expected 3 status registers, got {len(registers)}")
    status, fault_byte = registers[0] >> 8, registers[1] >> 8
    return GripperStatus(
        activated=bool(status & 0x01), go_to=bool(status & 0x08), state=(status >> 4) & 0x03,
        object=(status >> 6) & 0x03, fault=fault_byte & 0x0F, controller_fault=fault_byte >> 4,
        requested=registers[1] & 0xFF, position=registers[2] >> 8, current=registers[2] & 0xFF)


def fault_error(device: str, code: int) -> GripperFault:
    """The exception for gFLT `code` (unknown codes are reported as such, never ignored)."""
    text, hint, needs_reset = FAULTS.get(code, (f"unknown fault code {code}",
                                                "see the manual's fault table", True))
    return GripperFault(device, text, code, hint, needs_reset)


def width_to_count(width: float, cfg: RobotiqGripperConfig) -> int:
    """Fingertip width (m, clipped to [0, max_width]) -> position count."""
    w = float(np.clip(width, 0.0, cfg.max_width))
    span = cfg.closed_count - cfg.open_count
    return int(round(cfg.closed_count - w / cfg.max_width * span))


def count_to_width(count: int, cfg: RobotiqGripperConfig) -> float:
    """Position count -> fingertip width (m); counts beyond closed_count read as 0."""
    span = cfg.closed_count - cfg.open_count
    return float(np.clip((cfg.closed_count - count) / span, 0.0, 1.0) * cfg.max_width)


class RobotiqGripper:
    """The `Gripper` protocol on a 2F-85. Use as `async with RobotiqGripper(cfg) as g:`
    (connects, activates if needed, and on exit leaves the fingers where they are)."""

    def __init__(self, config: RobotiqGripperConfig) -> None:
        self.config = config
        self.max_width = config.max_width
        self.device = f"robotiq-2f85 at {config.port}"
        self._link = ModbusRtuLink(config.port, baudrate=config.baudrate,
                                   device_id=config.device_id, timeout_s=config.timeout_s,
                                   retries=config.retries, name="robotiq-2f85")
        self._requested = 0
        self._active = False

    async def __aenter__(self) -> RobotiqGripper:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.disconnect()

    async def connect(self) -> None:
        await self._link.connect()
        try:
            status = await self.status(check_faults=False)
            if not status.ready and self.config.activate_on_connect:
                await self.activate()
            else:
                self._requested = status.requested
                self._active = status.ready
        except BaseException:
            await self._link.close()
            raise

    async def disconnect(self) -> None:
        await self._link.close()

    # -- status ---------------------------------------------------------------------------
    async def status(self, check_faults: bool = True) -> GripperStatus:
        """Read the input registers; raises `GripperFault` if gFLT reports a fault."""
        status = decode_status(await self._link.read_registers(INPUT_REGISTER, 3))
        if check_faults and status.fault:
            raise fault_error(self.device, status.fault)
        return status

    async def activate(self) -> GripperStatus:
        """Reset (rACT = 0) then activate (rACT = 1) and wait for gSTA = 3. The fingers move
        during activation: keep the workspace between them clear."""
        cfg = self.config
        self._active = False
        await self._link.write_registers(OUTPUT_REGISTER, encode_request(False, False, 0, 0, 0))
        await self._link.write_registers(OUTPUT_REGISTER, encode_request(True, False, 0, 0, 0))
        deadline = time.monotonic() + cfg.activation_timeout_s
        while True:
            status = await self.status(check_faults=False)
            if status.fault and status.fault not in (0x05,):
                raise fault_error(self.device, status.fault)
            if status.ready:
                self._requested = status.requested
                self._active = True
                return status
            if time.monotonic() > deadline:
                raise DeviceTimeout(self.device, f"activation did not complete (gSTA = "
                                    f"{status.state})", cfg.activation_timeout_s)
            await asyncio.sleep(cfg.poll_period_s)

    # -- commands -------------------------------------------------------------------------
    async def move_to_count(self, position: int, speed: float | None = None,
                            force: float | None = None) -> None:
        """Request finger position `position` (0-255) at `speed`/`force` fractions.
        Never activates implicitly (activation moves the fingers): an inactive gripper is
        refused with gFLT 0x07's error, before anything is sent."""
        if not self._active:
            raise fault_error(self.device, 0x07)
        sp = self.config.speed if speed is None else speed
        fr = self.config.force if force is None else force
        if not (0.0 <= sp <= 1.0 and 0.0 <= fr <= 1.0):
            raise ValueError(f"speed {sp} and force {fr} must be fractions in [0, 1]")
        self._requested = int(position)
        await self._link.write_registers(OUTPUT_REGISTER, encode_request(
            True, True, int(position), int(round(sp * 255)), int(round(fr * 255))))

    async def set_width(self, width: float, speed: float | None = None,
                        force: float | None = None) -> None:
        await self.move_to_count(width_to_count(width, self.config), speed, force)

    async def open(self) -> None:
        await self.move_to_count(self.config.open_count)

    async def close(self) -> None:
        await self.move_to_count(255)

    async def wait_for_motion(self, timeout_s: float = 5.0) -> GripperStatus:
        """Poll until the fingers stop (gOBJ != 0) for the last request; raises
        `DeviceTimeout` if they still move after `timeout_s`, `GripperFault` on a fault."""
        deadline = time.monotonic() + timeout_s
        while True:
            status = await self.status()
            if status.requested == self._requested and status.object != OBJ_MOVING:
                return status
            if time.monotonic() > deadline:
                raise DeviceTimeout(self.device, f"fingers still moving towards "
                                    f"{self._requested} (at {status.position})", timeout_s)
            await asyncio.sleep(self.config.poll_period_s)

    # -- readings -------------------------------------------------------------------------
    async def width(self) -> float:
        return count_to_width((await self.status()).position, self.config)

    async def opening(self) -> float:
        return await self.width() / self.max_width

    async def is_holding(self) -> bool:
        """Stopped on contact while closing (gOBJ = 2) on the current request."""
        status = await self.status()
        return status.object == OBJ_CONTACT_CLOSING and status.requested == self._requested
