"""Kinesthetic teaching end to end, as on a robot: the runtime with the camera, gripper, F/T
and recorder actors; the gripper and the F/T sensor are the real Robotiq drivers talking
Modbus RTU to their emulators on pseudo-terminals, the arm and camera the simulated ones
(behind the same `Arm` and `Camera` protocols as the Franka and the Basler). A scripted hand
moves the arm while it is in teaching mode; keys start, grip and stop; the demo written is
the one that happened."""

import asyncio
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pymodbus")
pytest.importorskip("serial")

from robotap.actor_registry import Resources  # noqa: E402
from robotap.config import RuntimeConfig  # noqa: E402
from robotap.config_loader import load_config  # noqa: E402
from robotap.demo_format import list_demos, read_demo  # noqa: E402
from robotap.drivers.robotiq.config import FT300Config, RobotiqGripperConfig  # noqa: E402
from robotap.drivers.robotiq.emulator import FT300Emulator, Gripper2F85Emulator  # noqa: E402
from robotap.drivers.robotiq.ft300 import RobotiqFT300  # noqa: E402
from robotap.drivers.robotiq.gripper import RobotiqGripper  # noqa: E402
from robotap.drivers.sim.devices import SimWorld  # noqa: E402
from robotap.runtime import run  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow


async def test_a_taught_demo_through_the_robotiq_drivers_and_their_emulators(
        tmp_path, monkeypatch, teaching_config):
    cfg_file = teaching_config(tmp_path, "closed_width_m = 0.02\n")
    cfg = load_config(cfg_file, RuntimeConfig)
    world = SimWorld.create(cfg.sim)
    world.clock.pace_realtime()
    arm = world.arm

    async def keys_and_hand():
        # A person: wait for the devices (the 2F-85 activates, the FT 300 zeroes), start a
        # demo, push the arm 5 cm along the camera's x by hand, close the gripper, stop and
        # save, quit.
        await asyncio.sleep(4.0)
        yield "r"
        await asyncio.sleep(0.3)
        assert arm.teaching, "the arm must be in teaching mode while recording"
        arm.hand_velocity(np.array([0.05, 0.0, 0.0, 0.0]))
        await asyncio.sleep(1.0)
        arm.hand_velocity(np.zeros(4))
        yield "g"
        await asyncio.sleep(1.0)
        yield "r"
        await asyncio.sleep(0.5)
        assert not arm.teaching, "teaching mode must end with the recording"
        yield "q"

    monkeypatch.setattr("robotap.actors.recorder.terminal_keys", keys_and_hand)
    with Gripper2F85Emulator() as grip_emu, FT300Emulator(stream_hz=200.0) as ft_emu:
        gripper = RobotiqGripper(RobotiqGripperConfig(
            port=grip_emu.port, timeout_s=1.0, activation_timeout_s=3.0, retries=1))
        ft = RobotiqFT300(FT300Config(port=ft_emu.port, timeout_s=1.0, stale_after_s=1.0,
                                      retries=1))
        async with gripper, ft:
            res = Resources(camera=world.camera, arm=arm, gripper=gripper, force_torque=ft,
                            world=world, clock=world.clock, run_dir=tmp_path / "run")
            report = await asyncio.wait_for(run(cfg, cfg.runtime.actors, resources=res), 60)
    assert not report.failed, report
    [path] = list_demos(tmp_path / "demos")
    demo = read_demo(path)
    x = demo.array("ee_pose")[:, 0]
    width = demo.array("gripper_width")
    assert 15 <= len(demo) <= 40, len(demo)  # about 2.5 s at 10 Hz
    # The hand moved the camera 5 cm (0.05 m/s for 1 s) along its x; the gripper closed to
    # 20 mm through the emulated 2F-85; the F/T stream was read through its emulator.
    assert abs(abs(x[-1] - x[0]) - 0.05) < 0.015, (x[0], x[-1])
    assert width[0] > 0.08 and abs(width[-1] - 0.02) < 0.005, (width[0], width[-1])
    assert np.isfinite(demo.array("wrench")).all()
