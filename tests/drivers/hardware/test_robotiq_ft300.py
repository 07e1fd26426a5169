"""The real FT 300 driver (pymodbus for registers, pyserial for the stream) against the
RTU emulator on a pty pair."""

from __future__ import annotations

import asyncio
import struct
import time
from collections.abc import Iterator

import numpy as np
import pytest

pytest.importorskip("pymodbus")
pytest.importorskip("serial")

from robotap.drivers.errors import DeviceDisconnected, DeviceTimeout  # noqa: E402
from robotap.drivers.protocols import ForceTorque  # noqa: E402
from robotap.drivers.robotiq.config import FT300Config  # noqa: E402
from robotap.drivers.robotiq.emulator import FT300Emulator  # noqa: E402
from robotap.drivers.robotiq.ft300 import (  # noqa: E402
    RobotiqFT300,
    decode_registers,
    decode_stream_frame,
    sensor_to_ee,
    split_stream,
)
from robotap.drivers.robotiq.modbus import with_crc  # noqa: E402

WRENCH = [1.5, -2.25, 10.0, 0.125, -0.2, 0.05]
ROT_Z_90 = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]


@pytest.fixture
def emulator() -> Iterator[FT300Emulator]:
    with FT300Emulator(stream_hz=200.0) as emu:
        emu.wrench = list(WRENCH)
        yield emu


async def wait_until(condition, timeout_s: float = 1.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        await asyncio.sleep(0.005)


def config_for(emu: FT300Emulator, **kw: object) -> FT300Config:
    # Generous timeouts: a loaded CI machine can hold a reply back ~0.2 s (measured).
    kw.setdefault("stale_after_s", 1.0)
    kw.setdefault("retries", 1)
    return FT300Config(port=emu.port, timeout_s=1.0, **kw)


def test_register_and_stream_decoding() -> None:
    regs = [150, (-225) & 0xFFFF, 1000, 125, (-200) & 0xFFFF, 50]
    np.testing.assert_allclose(decode_registers(regs), WRENCH)
    frame = with_crc(b"\x20\x4e" + struct.pack("<6h", 150, -225, 1000, 125, -200, 50))
    np.testing.assert_allclose(decode_stream_frame(frame), WRENCH)
    with pytest.raises(ValueError, match="bad CRC"):
        decode_stream_frame(frame[:-1] + bytes([frame[-1] ^ 1]))
    # A Modbus answer, noise, a corrupted frame, two good frames and half a frame.
    answer = with_crc(bytes.fromhex("0910019a0001"))
    corrupt = bytearray(frame)
    corrupt[5] ^= 0xFF
    buffer = bytearray(answer + b"\x20" + bytes(corrupt) + frame + frame + frame[:7])
    frames, skipped = split_stream(buffer)
    assert frames == [frame, frame]
    assert bytes(buffer) == frame[:7]
    assert skipped == len(answer) + 1 + len(corrupt)


def test_frame_conversion_rotates_forces_and_torques() -> None:
    w = np.array([1.0, 0.0, 2.0, 0.0, 3.0, 0.0])
    out = sensor_to_ee(w, np.array(ROT_Z_90), -1)
    np.testing.assert_allclose(out, [0.0, -1.0, -2.0, 3.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="not a rotation"):
        FT300Config(rotation_ee_sensor=[[1, 0, 0], [0, 1, 0], [0, 0, -1]])
    with pytest.raises(ValueError, match="3x3"):
        FT300Config(rotation_ee_sensor=[[1, 0], [0, 1]])


async def test_stream_mode_reads_the_latest_frame_in_ee_axes(emulator: FT300Emulator) -> None:
    async with RobotiqFT300(config_for(emulator, rotation_ee_sensor=ROT_Z_90)) as ft:
        assert isinstance(ft, ForceTorque)
        assert ft.serial_number == "EMU00001"
        assert emulator.streaming
        wrench, t0 = await ft.read()
        expected = sensor_to_ee(np.array(WRENCH), np.array(ROT_Z_90), -1)
        np.testing.assert_allclose(wrench, expected, atol=1e-9)
        assert abs(time.monotonic_ns() - t0) < 0.1e9
        n0 = ft.frames
        await asyncio.sleep(0.3)
        assert ft.frames - n0 >= 3  # the stream keeps coming, without a request per frame
        requests = emulator.requests
        for _ in range(5):
            await ft.read()
        assert emulator.requests == requests
    await wait_until(lambda: not emulator.streaming)  # disconnect sent the 0xFF burst


async def test_zero_makes_the_current_reading_the_bias(emulator: FT300Emulator) -> None:
    async with RobotiqFT300(config_for(emulator, zero_samples=5)) as ft:
        await ft.zero()
        wrench, _ = await ft.read()
        np.testing.assert_allclose(wrench, 0.0, atol=1e-9)
        emulator.wrench = [w + d for w, d in zip(WRENCH, [0, 0, 5.0, 0, 0, 0.5], strict=True)]
        await wait_until(lambda: emulator.frames_sent > 0 and ft.frames > 0)
        n = ft.frames
        await wait_until(lambda: ft.frames >= n + 3)  # frames sent after the change
        wrench, _ = await ft.read()
        np.testing.assert_allclose(wrench, [0, 0, -5.0, 0, 0, -0.5], atol=1e-9)


async def test_poll_mode_reads_registers(emulator: FT300Emulator) -> None:
    async with RobotiqFT300(config_for(emulator, mode="poll", sign=1)) as ft:
        assert not emulator.streaming
        requests = emulator.requests
        wrench, _ = await ft.read()
        np.testing.assert_allclose(wrench, WRENCH)
        assert emulator.requests == requests + 1


async def test_a_sensor_left_streaming_is_stopped_before_modbus(emulator: FT300Emulator) -> None:
    emulator.write(410, [0x0200])
    assert emulator.streaming
    async with RobotiqFT300(config_for(emulator, mode="poll", sign=1)) as ft:
        np.testing.assert_allclose((await ft.read())[0], WRENCH)


async def test_silent_stream_is_reported_after_stale_after_s(emulator: FT300Emulator) -> None:
    async with RobotiqFT300(config_for(emulator, stale_after_s=0.25)) as ft:
        await ft.read()
        emulator.go_silent()
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout, match="stream silent"):
            while time.monotonic() - t0 < 2.0:
                await ft.read()
                await asyncio.sleep(0.01)
        assert time.monotonic() - t0 < 1.5  # stale_after_s = 0.25


async def test_unplugged_sensor_mid_stream_is_an_error(emulator: FT300Emulator) -> None:
    async with RobotiqFT300(config_for(emulator, stale_after_s=0.25)) as ft:
        await ft.read()
        emulator.hang_up()
        t0 = time.monotonic()
        with pytest.raises((DeviceDisconnected, DeviceTimeout)):
            while time.monotonic() - t0 < 2.0:
                await ft.read()
                await asyncio.sleep(0.01)
        assert time.monotonic() - t0 < 1.5  # stale_after_s = 0.25


async def test_no_sensor_on_the_port_times_out(emulator: FT300Emulator) -> None:
    emulator.go_silent()
    with pytest.raises(DeviceTimeout, match="no response"):
        await RobotiqFT300(config_for(emulator)).connect()
