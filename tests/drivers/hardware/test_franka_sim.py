"""`FrankaArm` end to end through franky and libfranka's network protocol, against the
franky-sim MuJoCo server on loopback (runs only where `franky-sim` is installed: it is not in
the `dev` extra, it pulls in pinocchio). The same driver code that talks to a real robot."""

from __future__ import annotations

import asyncio
import contextlib
import os
from collections.abc import Iterator

import numpy as np
import pytest

franky = pytest.importorskip("franky")
pytest.importorskip("franky_sim")

from franky_sim import SimulationServer  # noqa: E402
from franky_sim.mujoco_simulator import MujocoSimulator  # noqa: E402

from robotap.drivers.errors import ArmFault, protective_stop  # noqa: E402
from robotap.drivers.frames import quat_to_matrix  # noqa: E402
from robotap.drivers.franka import Extrinsics, FrankaArm, FrankaConfig  # noqa: E402

pytestmark = pytest.mark.slow


@contextlib.contextmanager
def sim_keeping_up() -> Iterator[None]:
    """franky-sim serves libfranka's 1 kHz loop from Python threads; on a machine with every
    core busy it falls behind and libfranka times out. That says nothing about robotap's
    driver, so the test is skipped (with the reason), not failed."""
    try:
        yield
    except ArmFault as fault:
        if "UDP receive" in fault.reason or "state frozen" in fault.reason:
            pytest.skip(f"franky-sim could not keep up with libfranka here: {fault.reason}")
        raise


@pytest.fixture(autouse=True)
def scheduling_restored() -> Iterator[None]:
    """libfranka puts the thread that connects under SCHED_FIFO 99 when it can (as root, even
    with RealtimeConfig.Ignore), and every process started from it after inherits that: a
    later test's CPU hogs then starve everything else on the machine. Give the test process
    its scheduling back."""
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    yield
    if (os.sched_getscheduler(0), os.sched_getparam(0)) != (policy, param):
        os.sched_setscheduler(0, policy, param)


@pytest.fixture(scope="module")
def sim_host() -> Iterator[str]:
    with MujocoSimulator(enable_visualization=False) as sim:
        robot = sim.add_robot()
        with SimulationServer(sim) as server:
            server.run_async()
            yield robot.hostname


async def drive(arm: FrankaArm, twist: list[float], seconds: float) -> None:
    """Command `twist` at 10 Hz for `seconds`, stop, and wait (at most 2 s) for rest."""
    for _ in range(int(seconds * 10)):
        await arm.command_velocity(np.array(twist))
        await asyncio.sleep(0.1)
    for _ in range(20):
        await arm.stop()
        await asyncio.sleep(0.1)
        if np.linalg.norm((await arm.read()).velocity[:3]) < 0.002:
            return


async def test_camera_frame_velocity_moves_the_camera_that_way(sim_host: str) -> None:
    # A camera 8 cm beyond the flange, turned 90 degrees about the flange z: image-right is
    # the flange's y, so the conversion really has to use the extrinsics.
    s = np.sqrt(0.5)
    cfg = FrankaConfig(host=sim_host, realtime="ignore", controller="cartesian_impedance",
                       relative_dynamics_factor=0.3, max_linear_speed=0.1, state_timeout_s=1.0,
                       camera=Extrinsics(translation=[0.0, 0.0, 0.08],
                                         quaternion_wxyz=[s, 0.0, 0.0, s]))
    with sim_keeping_up():
        await check_directions(cfg)


async def check_directions(cfg: FrankaConfig) -> None:
    async with FrankaArm(cfg) as arm:
        start = await arm.read()
        r_base_cam = quat_to_matrix(start.quaternion)
        for axis, twist in ((2, [0, 0, 0.05, 0]), (0, [0.05, 0, 0, 0]), (1, [0, -0.05, 0, 0])):
            before = await arm.read()
            await drive(arm, twist, 0.8)
            after = await arm.read()
            moved = after.position - before.position
            direction = r_base_cam[:, axis] * np.sign(sum(twist))
            along = float(moved @ direction)
            assert along > 0.004, f"camera axis {axis}: moved {moved} (wanted along {direction})"
            assert np.linalg.norm(moved - along * direction) < 0.35 * along
            assert np.linalg.norm(after.velocity[:3]) < 0.005  # stopped
        # The camera orientation held (only translations were commanded).
        final = quat_to_matrix((await arm.read()).quaternion)
        assert np.abs(final - r_base_cam).max() < 0.05
        assert arm.fault is None and arm.commands == 24  # stops are not commands
        # (Teaching mode is not exercised here: franky-sim 1.0.4 does not implement
        # libfranka's SetGuidingMode command and drops the connection.)


@pytest.mark.parametrize("commands_before", [1, 3])
async def test_losing_the_robot_mid_run_is_a_fault(commands_before: int) -> None:
    # 1: the link dies as the first motion starts (franky then keeps returning normally on a
    # frozen state: the driver's state watch reports it); 3: mid-motion (libfranka raises).
    with MujocoSimulator(enable_visualization=False) as sim:
        robot = sim.add_robot()
        server = SimulationServer(sim)
        server.__enter__()
        try:
            server.run_async()
            arm = FrankaArm(FrankaConfig(host=robot.hostname, realtime="ignore"))
            with sim_keeping_up():  # before the link is cut, a timeout is the simulator's
                await arm.connect()
                for i in range(commands_before):
                    await arm.command_velocity(np.array([0.01, 0.0, 0.0, 0.0]))
                    if i + 1 < commands_before:
                        await asyncio.sleep(0.1)
        finally:
            server.__exit__(None, None, None)  # the robot goes away
        t0 = asyncio.get_running_loop().time()
        with pytest.raises(ArmFault, match="state frozen|UDP receive: Timeout") as info:
            for _ in range(50):
                await arm.command_velocity(np.array([0.01, 0.0, 0.0, 0.0]))
                await asyncio.sleep(0.1)
        assert info.value.kind in ("connection", "communication")
        assert not info.value.recoverable
        assert asyncio.get_running_loop().time() - t0 < 3.0
        assert protective_stop(info.value, "arm", 0).reason.startswith("franka at")
        await arm.disconnect()
