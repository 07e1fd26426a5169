"""Robotiq FT 300 force-torque sensor over Modbus RTU, implementing `ForceTorque`.

Register map (FT 300 instruction manual, "Modbus RTU" and "Data stream"):
- Holding registers 180-185 (FC03): Fx, Fy, Fz as int16 in N x 100, Mx, My, Mz as int16 in
  N m x 1000, sensor frame. 500-502 firmware version, 510-513 serial number (ASCII, two
  characters per register), 514 production year.
- Stream mode: writing 0x0200 to register 410 makes the sensor push 16-byte frames at
  100 Hz: 0x20 0x4E, six int16 little-endian (same scaling as the registers), then the
  Modbus CRC16 of the first 14 bytes (low byte first). The sensor no longer answers Modbus
  until a burst of 0xFF bytes (about 50) stops the stream.

Stream mode (the default): a reader thread parses frames and keeps the latest one with the
monotonic time it arrived; `read()` returns it without touching the wire and raises
`DeviceTimeout` once the newest frame is older than `stale_after_s` (a silent sensor is
reported, never served as a frozen value). Poll mode reads the registers on every `read()`.

Values are converted to the protocol's frame and sign: w_ee = sign * R_ee_sensor @ w_sensor
(forces and torques alike, origin kept at the sensor), then minus the bias set by `zero()`.
"""

from __future__ import annotations

import asyncio
import contextlib
import struct
import threading
import time
from typing import Any

import numpy as np

from robotap.drivers.errors import DeviceDisconnected, DeviceTimeout, DriverError
from robotap.drivers.robotiq.config import FT300Config
from robotap.drivers.robotiq.modbus import ModbusRtuLink, crc16, with_crc

WRENCH_REGISTER = 180
SERIAL_REGISTER = 510
STREAM_REGISTER = 410
STREAM_START = 0x0200
STREAM_HEADER = b"\x20\x4e"
FRAME_SIZE = 16
STOP_BURST = b"\xff" * 50
SCALE = np.array([100.0, 100.0, 100.0, 1000.0, 1000.0, 1000.0])  # counts per N, per N m


def decode_registers(registers: list[int]) -> np.ndarray:
    """Registers 180-185 (uint16 words of int16 values) -> wrench [6] (N, N m), sensor frame."""
    if len(registers) != 6:
        raise ValueError(f"expected 6 wrench registers, got {len(registers)}")
    signed = np.array([r - 0x10000 if r & 0x8000 else r for r in registers], dtype=float)
    return signed / SCALE


def decode_stream_frame(frame: bytes) -> np.ndarray:
    """One 16-byte stream frame -> wrench [6] (N, N m), sensor frame; ValueError if the
    header or the CRC is wrong."""
    if len(frame) != FRAME_SIZE or frame[:2] != STREAM_HEADER:
        raise ValueError(f"not an FT 300 stream frame: {frame.hex()}")
    if crc16(frame[:14]) != struct.unpack("<H", frame[14:])[0]:
        raise ValueError(f"FT 300 stream frame with a bad CRC: {frame.hex()}")
    return np.array(struct.unpack("<6h", frame[2:14]), dtype=float) / SCALE


def split_stream(buffer: bytearray) -> tuple[list[bytes], int]:
    """Take every complete, CRC-valid frame off the front of `buffer` (in place), skipping
    bytes that do not start one (a Modbus answer, noise). Returns (frames, bytes skipped)."""
    frames: list[bytes] = []
    skipped = 0
    while True:
        start = buffer.find(STREAM_HEADER)
        if start < 0:
            keep = 1 if buffer[-1:] == STREAM_HEADER[:1] else 0
            skipped += len(buffer) - keep
            del buffer[:len(buffer) - keep]
            return frames, skipped
        if start:
            skipped += start
            del buffer[:start]
        if len(buffer) < FRAME_SIZE:
            return frames, skipped
        frame = bytes(buffer[:FRAME_SIZE])
        if crc16(frame[:14]) == struct.unpack("<H", frame[14:])[0]:
            frames.append(frame)
            del buffer[:FRAME_SIZE]
        else:
            skipped += 1
            del buffer[:1]


def sensor_to_ee(wrench: np.ndarray, rotation_ee_sensor: np.ndarray, sign: int) -> np.ndarray:
    """Sensor-frame wrench [6] -> EE-axes wrench [6] (same origin)."""
    r = np.asarray(rotation_ee_sensor, dtype=float)
    w = np.asarray(wrench, dtype=float)
    return sign * np.concatenate([r @ w[:3], r @ w[3:]])


class RobotiqFT300:
    """The `ForceTorque` protocol on an FT 300. `async with RobotiqFT300(cfg) as ft:`."""

    def __init__(self, config: FT300Config) -> None:
        self.config = config
        self.device = f"robotiq-ft300 at {config.port}"
        self.serial_number = ""
        self._rotation = np.asarray(config.rotation_ee_sensor, dtype=float)
        self._bias = np.zeros(6)
        self._link: ModbusRtuLink | None = None
        self._serial: Any = None
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._lock = threading.Lock()
        self._latest: tuple[np.ndarray, int] | None = None
        self._frames = 0
        self._error: DriverError | None = None
        self.skipped_bytes = 0

    async def __aenter__(self) -> RobotiqFT300:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.disconnect()

    @property
    def frames(self) -> int:
        """Stream frames received so far."""
        return self._frames

    # -- life cycle -----------------------------------------------------------------------
    async def connect(self) -> None:
        cfg = self.config
        # A sensor left streaming by a previous run ignores Modbus until it is stopped.
        await asyncio.to_thread(self._send_stop_burst)
        self._link = ModbusRtuLink(cfg.port, baudrate=cfg.baudrate, device_id=cfg.device_id,
                                   timeout_s=cfg.timeout_s, retries=cfg.retries,
                                   name="robotiq-ft300")
        await self._link.connect()
        try:
            regs = await self._link.read_registers(SERIAL_REGISTER, 4)
            self.serial_number = b"".join(struct.pack(">H", r) for r in regs).rstrip(b"\0") \
                .decode("ascii", "replace")
            if cfg.mode == "poll":
                return
        except BaseException:
            await self._link.close()
            self._link = None
            raise
        await self._link.close()
        self._link = None
        await asyncio.to_thread(self._open_stream)
        wait_s = max(1.0, 10 * cfg.stale_after_s)
        deadline = time.monotonic() + wait_s
        while self._latest is None:
            self._raise_reader_error()
            if time.monotonic() > deadline:
                await self.disconnect()
                raise DeviceTimeout(self.device, "stream started but no frame arrived", wait_s)
            await asyncio.sleep(0.005)

    async def disconnect(self) -> None:
        self._running.clear()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 2.0)
            self._thread = None
        if self._serial is not None:
            ser, self._serial = self._serial, None
            with contextlib.suppress(Exception):
                ser.write(STOP_BURST)  # leave the sensor answering Modbus for the next run
                ser.flush()
            with contextlib.suppress(Exception):
                ser.close()
        if self._link is not None:
            await self._link.close()
            self._link = None

    # -- protocol -------------------------------------------------------------------------
    async def read(self) -> tuple[np.ndarray, int]:
        wrench, t_ns = await self._raw()
        return sensor_to_ee(wrench, self._rotation, self.config.sign) - self._bias, t_ns

    async def zero(self) -> None:
        """The mean of the next `zero_samples` readings becomes the zero."""
        samples = []
        last_t = -1
        deadline = time.monotonic() + self.config.zero_samples * 0.02 + 1.0
        while len(samples) < self.config.zero_samples:
            wrench, t_ns = await self._raw()
            if t_ns != last_t:
                samples.append(sensor_to_ee(wrench, self._rotation, self.config.sign))
                last_t = t_ns
            elif time.monotonic() > deadline:
                raise DeviceTimeout(self.device, "too few fresh samples to zero", 1.0)
            else:
                await asyncio.sleep(0.002)
        self._bias = np.mean(samples, axis=0)

    async def _raw(self) -> tuple[np.ndarray, int]:
        if self.config.mode == "poll":
            if self._link is None:
                raise DeviceDisconnected(self.device, "not connected (call connect() first)")
            regs = await self._link.read_registers(WRENCH_REGISTER, 6)
            return decode_registers(regs), time.monotonic_ns()
        self._raise_reader_error()
        with self._lock:
            latest = self._latest
        if latest is None:
            raise DeviceDisconnected(self.device, "not streaming (call connect() first)")
        age_s = (time.monotonic_ns() - latest[1]) / 1e9
        if age_s > self.config.stale_after_s:
            raise DeviceTimeout(self.device, f"stream silent: newest frame is {age_s:.3f} s old",
                                self.config.stale_after_s)
        return latest

    # -- stream (reader thread) -----------------------------------------------------------
    def _open_serial(self) -> Any:
        try:
            import serial
        except ImportError as e:
            raise ImportError("the FT 300 driver needs pyserial: python3 tasks.py setup --extras robotiq (from the robotap checkout)"
                              ) from e
        try:
            return serial.Serial(self.config.port, self.config.baudrate, bytesize=8, parity="N",
                                 stopbits=1, timeout=0.02)
        except (serial.SerialException, OSError) as e:
            raise DeviceDisconnected(self.device, f"cannot open the serial port: {e}") from e

    def _send_stop_burst(self) -> None:
        ser = self._open_serial()
        try:
            ser.write(STOP_BURST)
            ser.flush()
            time.sleep(0.05)
            ser.reset_input_buffer()
        finally:
            ser.close()

    def _open_stream(self) -> None:
        self._serial = self._open_serial()
        self._serial.reset_input_buffer()
        start = with_crc(bytes((self.config.device_id, 0x10)) + struct.pack(
            ">HHBH", STREAM_REGISTER, 1, 2, STREAM_START))
        self._serial.write(start)
        self._running.set()
        self._thread = threading.Thread(target=self._read_stream, daemon=True,
                                        name=f"ft300-{self.config.port}")
        self._thread.start()

    def _read_stream(self) -> None:
        buffer = bytearray()
        ser = self._serial
        while self._running.is_set():
            try:
                data = ser.read(256)
            except Exception as e:  # SerialException / OSError: port gone
                self._error = DeviceDisconnected(self.device, f"stream read failed: {e}")
                return
            if not data:
                continue
            now = time.monotonic_ns()
            buffer += data
            frames, skipped = split_stream(buffer)
            self.skipped_bytes += skipped
            if frames:
                wrench = decode_stream_frame(frames[-1])
                with self._lock:
                    self._latest = (wrench, now)
                    self._frames += len(frames)

    def _raise_reader_error(self) -> None:
        if self._error is not None:
            raise self._error
