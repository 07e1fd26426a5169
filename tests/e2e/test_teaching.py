"""Kinesthetic teaching end to end, as on a robot: the runtime with the camera, gripper, F/T
and recorder actors; the gripper and the F/T sensor are the real Robotiq drivers talking
Modbus RTU to their emulators on pseudo-terminals, the arm and camera the simulated ones
(behind the same `Arm` and `Camera` protocols as the Franka and the Basler). A scripted hand
moves the arm while it is in teaching mode; keys start, grip and stop; the demo written is
the one that happened."""

import asyncio
import textwrap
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


# ------------------------------------------------------------------ teach, plan, run
# The whole workflow of docs/hardware.md on the emulated cell: four demos taught by a
# scripted hand through `configs/<robot>_record.toml`'s actors, `robotap-plan build`, then the
# task run by `configs/<robot>_run.toml`'s actors. The gripper and the F/T sensor are the
# Robotiq drivers over Modbus; their emulators stand in for the devices' mechanics, coupled to
# the simulated cell: the fingers move where the emulated 2F-85 says they are, and the
# emulated FT 300 measures the simulated wrench.
TAUGHT_SEEDS = (0, 1, 2, 3)
RUN_SEED = 1000


def _cell_config(folder: Path, actors: list[str], extra: str = "") -> Path:
    path = folder / f"cell_{len(actors)}.toml"
    path.write_text(textwrap.dedent(f"""
        include = ["{REPO}/configs/sim_pick_place.toml"]
        [runtime]
        actors = {actors!r}
        runs_dir = "{folder}/runs"
        status_period_s = 60.0
        [sim]
        camera_width = 320
        camera_height = 240
        realtime = true
        [episodes]
        count = 0
        [recorder]
        out_dir = "{folder}/demos"
        task = "pick_place"
        closed_width_m = 0.0
        [plan]
        path = "{folder}/taught.plan"
        [planning]
        cache_dir = "{folder}/cache"
        [monitor]
        sink = "none"
    """) + extra)
    return path


def _restart_scene(world: SimWorld, seed: int) -> None:
    """The person puts the scene back for the next demo: the task's objects for `seed` and
    the arm at home, while time (the wall clock the devices run on) goes on."""
    now = world.clock.now_ns()
    world.task.reset(world.physics, seed)
    world.clock.offset_ns = now - world.physics.time_ns


async def _couple(world: SimWorld, grip_emu, ft_emu, grip_cfg: RobotiqGripperConfig) -> None:
    """The emulated devices' mechanics in the simulated cell, every 5 ms of its time."""
    from robotap.drivers.robotiq.gripper import count_to_width

    while True:
        world.physics.set_gripper_width(count_to_width(int(round(grip_emu.position)), grip_cfg))
        ft_emu.wrench = [float(v) for v in world.physics.wrench()]
        await world.clock.sleep_until(world.clock.now_ns() + 5_000_000)


def _robotiq(grip_emu, ft_emu) -> tuple[RobotiqGripper, RobotiqFT300]:
    return (RobotiqGripper(RobotiqGripperConfig(port=grip_emu.port, timeout_s=1.0,
                                                activation_timeout_s=3.0, retries=1)),
            RobotiqFT300(FT300Config(port=ft_emu.port, timeout_s=1.0, stale_after_s=1.0,
                                     retries=1)))


def test_taught_demos_plan_and_run_on_the_emulated_cell(tmp_path, monkeypatch):
    from robotap.actor_registry import open_resources
    from robotap.cli import plan as plan_cli
    from robotap.sim.demonstrator import Demonstrator, Style, script_for

    record_cfg = load_config(_cell_config(tmp_path, ["camera", "gripper", "ft", "recorder"]),
                             RuntimeConfig)
    world = SimWorld.create(record_cfg.sim)
    world.clock.pace_realtime()
    arm = world.arm
    period_ns = 100_000_000

    async def keys_and_hand():
        # A person at the cell: wait for the devices, then for each demo put the scene back,
        # start, move the arm by its cuff as the scripted demonstrator would, grip and release
        # with the key, stop and save. Then quit.
        await asyncio.sleep(2.0)
        for seed in TAUGHT_SEEDS:
            _restart_scene(world, seed)
            yield "r"
            for _ in range(600):  # the last demo may still be being written (slow if loaded)
                if arm.teaching:
                    break
                await asyncio.sleep(0.05)
            assert arm.teaching
            rng = np.random.default_rng([seed, 7919])
            closed = False
            for action in script_for(world.task, Demonstrator(world.physics, rng,
                                                                Style.sample(rng))):
                if (action.gripper_width < 0.5 * 0.085) != closed:
                    closed = not closed
                    yield "g"
                arm.hand_velocity(action.velocity)
                await world.clock.sleep_until(world.clock.now_ns() + period_ns)
            arm.hand_velocity(np.zeros(4))
            if closed:
                yield "g"
            yield "r"
            await asyncio.sleep(0.5)
        yield "q"

    async def teach(grip_emu, ft_emu):
        gripper, ft = _robotiq(grip_emu, ft_emu)
        async with gripper, ft:
            coupling = asyncio.create_task(_couple(world, grip_emu, ft_emu, gripper.config))
            res = Resources(camera=world.camera, arm=arm, gripper=gripper, force_torque=ft,
                            world=world, clock=world.clock, run_dir=tmp_path / "rec")
            try:
                return await asyncio.wait_for(run(record_cfg, record_cfg.runtime.actors,
                                                  resources=res), 300)
            finally:
                coupling.cancel()

    async def run_task(grip_emu, ft_emu, cfg):
        gripper, ft = _robotiq(grip_emu, ft_emu)
        async with gripper, ft:
            _restart_scene(world, RUN_SEED)
            res = open_resources(cfg, cfg.runtime.actors, tmp_path / "run", world=world)
            res.gripper, res.force_torque = gripper, ft
            coupling = asyncio.create_task(_couple(world, grip_emu, ft_emu, gripper.config))
            try:
                return await asyncio.wait_for(run(cfg, cfg.runtime.actors, resources=res), 300)
            finally:
                coupling.cancel()

    monkeypatch.setattr("robotap.actors.recorder.terminal_keys", keys_and_hand)
    with Gripper2F85Emulator() as grip_emu, FT300Emulator(stream_hz=200.0) as ft_emu:
        report = asyncio.run(teach(grip_emu, ft_emu))
        assert not report.failed, report
        demos = list_demos(tmp_path / "demos")
        assert len(demos) == len(TAUGHT_SEEDS)
        for path in demos:
            demo = read_demo(path)
            width = demo.array("gripper_width")
            # Each demo grasped (the 2F-85 closed through its driver) and let go again.
            assert width.min() < 0.01 and width[0] > 0.08 and width[-1] > 0.08, path

        run_actors = ["camera", "tracker", "servo", "sequencer", "gripper", "ft", "force",
                      "arm"]
        run_file = _cell_config(tmp_path, run_actors)
        # The plan with the run config's own planner settings, as a user builds it.
        assert plan_cli.main(["build", "--demos", str(tmp_path / "demos"), "--config",
                              str(run_file), "--out", str(tmp_path / "taught.plan")]) == 0
        cfg = load_config(run_file, RuntimeConfig)
        assert cfg.tracker.backend == "classical" and cfg.episodes.selection == "paper"
        report = asyncio.run(run_task(grip_emu, ft_emu, cfg))
    assert not report.failed, report
    score = world.task.score(world.physics)
    print("taught cell, seed", RUN_SEED, score)
    assert world.task.success(world.physics), score
    assert score["placement_error_mm"] < 15.0, score
