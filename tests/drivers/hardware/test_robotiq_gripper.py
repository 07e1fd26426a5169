"""The real 2F-85 driver (pymodbus RTU client) against the RTU emulator on a pty pair."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest

pytest.importorskip("pymodbus")
pytest.importorskip("serial")

from robotap.drivers.errors import DeviceDisconnected, DeviceTimeout, GripperFault  # noqa: E402
from robotap.drivers.protocols import Gripper  # noqa: E402
from robotap.drivers.robotiq.config import RobotiqGripperConfig  # noqa: E402
from robotap.drivers.robotiq.emulator import Gripper2F85Emulator  # noqa: E402
from robotap.drivers.robotiq.gripper import (  # noqa: E402
    OBJ_AT_REQUEST,
    OBJ_CONTACT_CLOSING,
    RobotiqGripper,
    count_to_width,
    decode_status,
    encode_request,
    width_to_count,
)
from robotap.drivers.robotiq.modbus import with_crc  # noqa: E402


@pytest.fixture
def emulator() -> Iterator[Gripper2F85Emulator]:
    with Gripper2F85Emulator(object_at=120) as emu:
        yield emu


def config_for(emu: Gripper2F85Emulator, **kw: object) -> RobotiqGripperConfig:
    # Generous: on a machine with every core busy, a reply through the pty was seen held
    # back 0.2 s, and (rarely) never seen by the client within 1 s; one retry covers that.
    kw.setdefault("retries", 1)
    return RobotiqGripperConfig(port=emu.port, timeout_s=1.0, activation_timeout_s=3.0,
                                poll_period_s=0.005, **kw)


def test_register_encoding_matches_the_manuals_example_frames() -> None:
    # Manual, "Modbus RTU example": activation request, then "close at full speed and force".
    assert with_crc(bytes.fromhex("091003E8000306000000000000")).hex() == \
        "091003e800030600000000000073" + "30"
    assert encode_request(True, True, 0xFF, 0xFF, 0xFF) == [0x0900, 0x00FF, 0xFFFF]
    assert encode_request(True, False, 0, 0, 0) == [0x0100, 0, 0]
    # "Read status until closing is complete": 09 03 06 B9 00 00 FF BD 00
    status = decode_status([0xB900, 0x00FF, 0xBD00])
    assert (status.activated, status.go_to, status.state) == (True, True, 3)
    assert status.object == OBJ_CONTACT_CLOSING
    assert (status.fault, status.requested, status.position, status.current) == (0, 255, 0xBD, 0)
    assert decode_status([0x3100, 0x0E00 | 7, 0]).fault == 0x0E
    with pytest.raises(ValueError, match="position 256"):
        encode_request(True, True, 256, 0, 0)


def test_width_and_counts_are_inverse_and_clipped() -> None:
    cfg = RobotiqGripperConfig(closed_count=230)
    assert width_to_count(cfg.max_width, cfg) == 0
    assert width_to_count(0.0, cfg) == 230
    assert width_to_count(1.0, cfg) == 0 and width_to_count(-1.0, cfg) == 230
    assert count_to_width(115, cfg) == pytest.approx(0.0425)
    assert count_to_width(255, cfg) == 0.0
    with pytest.raises(ValueError, match="closed_count"):
        RobotiqGripperConfig(open_count=100, closed_count=50)


async def test_connect_runs_the_activation_sequence(emulator: Gripper2F85Emulator) -> None:
    assert emulator.g_sta == 0
    async with RobotiqGripper(config_for(emulator)) as gripper:
        assert isinstance(gripper, Gripper)
        status = await gripper.status()
        assert status.ready and status.state == 3
        assert emulator.activations == 1
        assert emulator.output == [0x0100, 0, 0]  # rACT set, nothing else requested
    # An already activated gripper is not re-activated (its fingers would move).
    async with RobotiqGripper(config_for(emulator)):
        assert emulator.activations == 1


async def test_grasp_stops_on_the_object_and_reports_holding(
        emulator: Gripper2F85Emulator) -> None:
    async with RobotiqGripper(config_for(emulator, speed=1.0, force=0.2)) as gripper:
        await gripper.close()
        assert (emulator.r_pr, emulator.r_sp, emulator.r_fr) == (255, 255, 51)
        status = await gripper.wait_for_motion(timeout_s=5.0)
        assert status.object == OBJ_CONTACT_CLOSING and status.position == 120
        assert await gripper.is_holding()
        assert await gripper.width() == pytest.approx(count_to_width(120, gripper.config))
        await gripper.open()
        status = await gripper.wait_for_motion(timeout_s=5.0)
        assert status.object == OBJ_AT_REQUEST
        assert not await gripper.is_holding()
        assert await gripper.opening() == pytest.approx(1.0)


async def test_set_width_without_object_reaches_the_request() -> None:
    with Gripper2F85Emulator(object_at=None) as emu:
        async with RobotiqGripper(config_for(emu)) as gripper:
            await gripper.set_width(0.030, speed=0.5)
            assert emu.r_sp == 128
            status = await gripper.wait_for_motion(timeout_s=5.0)
            assert status.object == OBJ_AT_REQUEST
            assert status.position == width_to_count(0.030, gripper.config)
            assert await gripper.width() == pytest.approx(0.030, abs=0.085 / 230)
            assert not await gripper.is_holding()
            with pytest.raises(ValueError, match="fractions"):
                await gripper.set_width(0.01, force=1.5)


async def test_a_major_fault_is_a_clear_error_until_reactivation(
        emulator: Gripper2F85Emulator) -> None:
    async with RobotiqGripper(config_for(emulator)) as gripper:
        emulator.inject_fault(0x0E)
        with pytest.raises(GripperFault, match="overcurrent") as info:
            await gripper.width()
        assert info.value.code == 0x0E and info.value.needs_reset
        assert emulator.port in str(info.value)
        with pytest.raises(GripperFault):
            await gripper.is_holding()
        await gripper.activate()  # rACT 0 -> 1 clears it
        assert (await gripper.status()).fault == 0


async def test_an_action_before_activation_is_rejected(emulator: Gripper2F85Emulator) -> None:
    async with RobotiqGripper(config_for(emulator, activate_on_connect=False)) as gripper:
        with pytest.raises(GripperFault, match="activation bit") as info:
            await gripper.close()
        assert info.value.code == 0x07 and not info.value.needs_reset
        assert emulator.activations == 0 and emulator.output == [0, 0, 0]  # nothing sent
        await gripper.activate()
        await gripper.close()
        assert (await gripper.wait_for_motion(timeout_s=5.0)).object == OBJ_CONTACT_CLOSING


async def test_device_going_silent_mid_grasp_times_out(emulator: Gripper2F85Emulator) -> None:
    emulator.object_at = None
    async with RobotiqGripper(config_for(emulator, speed=0.0)) as gripper:
        await gripper.close()
        emulator.go_silent()
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout, match="no response"):
            await gripper.wait_for_motion(timeout_s=20.0)
        assert time.monotonic() - t0 < 5.0  # one request and its retry (2 x 1 s), not 20 s
        with pytest.raises(DeviceTimeout, match="write 3 at 1000"):
            await gripper.open()  # the write itself is not answered either
        emulator.silent = False  # the device is back: the same connection works again
        await gripper.open()
        assert (await gripper.wait_for_motion(timeout_s=5.0)).object == OBJ_AT_REQUEST


async def test_port_vanishing_mid_command_is_a_disconnect(emulator: Gripper2F85Emulator) -> None:
    async with RobotiqGripper(config_for(emulator)) as gripper:
        await gripper.set_width(0.02)
        emulator.hang_up()
        t0 = time.monotonic()
        with pytest.raises((DeviceDisconnected, DeviceTimeout)) as info:
            await gripper.wait_for_motion(timeout_s=20.0)
        assert time.monotonic() - t0 < 5.0
        assert emulator.port in str(info.value)
        with pytest.raises((DeviceDisconnected, DeviceTimeout)):
            await gripper.set_width(0.05)


async def test_activation_that_never_completes_times_out() -> None:
    with Gripper2F85Emulator(activation_s=30.0) as emu:
        cfg = RobotiqGripperConfig(port=emu.port, timeout_s=1.0, retries=1, activation_timeout_s=0.3)
        with pytest.raises(DeviceTimeout, match="activation did not complete"):
            await RobotiqGripper(cfg).connect()


async def test_missing_port_names_the_port() -> None:
    cfg = RobotiqGripperConfig(port="/dev/does-not-exist-robotiq")
    with pytest.raises(DeviceDisconnected, match="/dev/does-not-exist-robotiq"):
        await RobotiqGripper(cfg).connect()
