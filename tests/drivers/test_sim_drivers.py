"""Sim drivers: velocity commands move the wrist the commanded way in the camera frame; the
wrist sensor reads a held object's weight and the pressing force; the sim clock drives time."""

import asyncio
import math

import numpy as np
import pytest

from robotap.drivers.protocols import Arm, Camera, ForceTorque, Gripper
from robotap.drivers.sim import SimWorld
from robotap.sim import robot
from robotap.sim.config import SimConfig
from robotap.sim.demonstrator import Demonstrator, Style


@pytest.fixture(scope="module")
def world():
    return SimWorld.create(SimConfig(task="pick_place", seed=0, camera_width=64,
                                     camera_height=48))


def test_devices_implement_protocols(world):
    assert isinstance(world.camera, Camera)
    assert isinstance(world.arm, Arm)
    assert isinstance(world.gripper, Gripper)
    assert isinstance(world.force_torque, ForceTorque)


async def _move(world, command, seconds):
    arm = world.arm
    start = await arm.read()
    await arm.command_velocity(np.asarray(command, float))
    t_end = world.clock.now_ns() + int(seconds * 1e9)
    runner = asyncio.create_task(world.clock.run(until_ns=t_end + 400_000_000))
    await world.clock.sleep_until(t_end)
    await arm.stop()
    await runner  # lets the wrist catch up with the setpoint
    return start, await arm.read()


def _rot(q):
    import mujoco
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, float))
    return m.reshape(3, 3)


@pytest.mark.parametrize("axis,speed", [(0, 0.05), (1, -0.04), (2, 0.03), (0, -0.03)])
async def test_velocity_moves_along_camera_axes(world, axis, speed):
    world.reset(0)
    cmd = np.zeros(4)
    cmd[axis] = speed
    a, b = await _move(world, cmd, 1.0)
    d_cam = _rot(a.quaternion).T @ (b.position - a.position)
    want = np.zeros(3)
    want[axis] = speed * 1.0
    assert d_cam[axis] == pytest.approx(want[axis], rel=0.1)
    off = np.delete(d_cam, axis)
    assert np.all(np.abs(off) < 0.1 * abs(want[axis]))


async def test_rotation_about_optical_axis(world):
    world.reset(0)
    a, b = await _move(world, [0, 0, 0, 0.4], 1.0)
    rel = _rot(a.quaternion).T @ _rot(b.quaternion)  # rotation in the camera frame
    angle = math.atan2(rel[1, 0], rel[0, 0])
    assert angle == pytest.approx(0.4, rel=0.1)
    assert np.linalg.norm(b.position - a.position) < 0.004  # it turns about the lens


async def test_velocity_is_measured_in_camera_frame(world):
    world.reset(0)
    await world.arm.command_velocity(np.array([0.0, 0.05, 0.0, 0.0]))
    await world.clock.run(until_ns=world.clock.now_ns() + 1_000_000_000)
    v = (await world.arm.read()).velocity
    assert v[1] == pytest.approx(0.05, rel=0.1)
    assert abs(v[0]) < 0.005 and abs(v[2]) < 0.005


def _drive(world, script):
    ph = world.physics
    for action in script:
        ph.set_ee_velocity(action.velocity)
        ph.set_gripper_width(action.gripper_width)
        ph.step(ph.substeps)


async def test_force_sensor_reads_held_weight(world):
    world.reset(0)
    ph = world.physics
    demo = Demonstrator(ph, np.random.default_rng(0), Style())
    _drive(world, demo.pick("cube", grasp_z=0.0225, symmetry=math.pi / 2))
    _drive(world, demo.hold(0.5))
    assert await world.gripper.is_holding()
    wrench, _ = await world.force_torque.read()
    weight = ph.model.body("cube").mass[0] * 9.81
    assert wrench[2] == pytest.approx(-weight, rel=0.1)
    assert np.all(np.abs(wrench[:2]) < 0.1 * weight)
    await world.gripper.open()
    demo.width = robot.MAX_WIDTH  # the script's gripper command follows the driver's
    _drive(world, demo.hold(1.0))
    assert await world.gripper.opening() == pytest.approx(1.0, abs=0.02)
    assert not await world.gripper.is_holding()
    wrench, _ = await world.force_torque.read()
    assert abs(wrench[2]) < 0.1 * weight


async def test_force_sensor_reads_pressing_force(world):
    world.reset(0)
    ph = world.physics
    demo = Demonstrator(ph, np.random.default_rng(0), Style())
    # Fingertips straight down onto bare table, then a force loop to 1.5 N as in the paper.
    for i, body in enumerate(("cube", "pad", "distractor_0", "distractor_1")):
        ph.set_free_body_pose(body, np.array([-0.4 + 0.15 * i, 0.4, 0.03]), 0.0)
    tcp = ph.tcp_position()
    _drive(world, demo.move_tcp(np.array([tcp[0], tcp[1], 0.03]), 0.0))
    _drive(world, demo.grip(0.0))
    for _ in range(60):
        f = float(ph.wrench()[2])
        vz = np.clip(0.004 * (1.5 - f) + 0.004 * (f < 0.2), -0.03, 0.03)
        ph.set_ee_velocity(np.array([0, 0, vz, 0]))
        ph.step(ph.substeps)
    ph.set_ee_velocity(np.zeros(4))
    ph.step(ph.substeps)
    fz = float(ph.wrench()[2])
    contact = -(ph.body_contact_force("finger_left", "world")[2]
                + ph.body_contact_force("finger_right", "world")[2])  # force on the table
    table_up = -contact
    assert fz == pytest.approx(1.5, rel=0.1)
    assert table_up == pytest.approx(fz, rel=0.1)
    # Impedance: the setpoint leads the blocked wrist by F / kp.
    lead = ph.controller.setpoint_pos[2] - ph.ee_pose()[0][2]
    assert -lead * robot.KP_Z == pytest.approx(fz, rel=0.15)


async def test_sim_clock_wakes_sleepers_in_order(world):
    world.reset(0)
    clock = world.clock
    t0 = clock.now_ns()
    woke = []

    async def sleeper(dt_ms):
        await clock.sleep_until(t0 + dt_ms * 1_000_000)
        woke.append((dt_ms, clock.now_ns() - t0))

    tasks = [asyncio.create_task(sleeper(d)) for d in (300, 100, 200)]
    await clock.run(until_ns=t0 + 500_000_000)
    await asyncio.gather(*tasks)
    assert [w[0] for w in woke] == [100, 200, 300]
    step_ns = world.physics.model.opt.timestep * 1e9
    for dt_ms, at in woke:
        assert dt_ms * 1e6 <= at < dt_ms * 1e6 + step_ns + 1
    assert clock.now_ns() - t0 >= 500_000_000


async def test_a_held_sim_clock_steps_no_more_physics_while_the_run_winds_down(world):
    # A run's stop is requested at t; an actor then takes wall time to wind down (a recording
    # flushed by its thread) while another task still sleeps on sim time (press_slide's
    # scoring observer). The physics must stay at t: before, it stepped on for as many
    # control periods as the wind-down took in wall time, so the end state changed from run
    # to run (press_slide seed 1000: 77.1 or 77.2 s, two state digests).
    import time

    from robotap.actors.supervisor import Supervisor
    from robotap.bus import FakeBus

    world.reset(0)
    clock = world.clock
    t0 = clock.now_ns()
    period = 100_000_000
    observed = []

    async def observer():  # wakes every period, like `episodes._observe_task`
        t = clock.now_ns()
        while True:
            t += period
            await clock.sleep_until(t)
            observed.append(clock.now_ns())

    sup = Supervisor(FakeBus(), clock, [], on_stop_requested=clock.hold)
    driver = asyncio.create_task(clock.run())
    watcher = asyncio.create_task(observer())
    await clock.sleep_until(t0 + 3 * period)
    sup.request_stop("plan succeeded")
    stopped_at = clock.now_ns()
    wind_down = time.monotonic() + 0.2
    while time.monotonic() < wind_down:  # the wall time an on_stop takes
        await asyncio.sleep(0.005)
    assert clock.now_ns() == stopped_at
    assert not observed or observed[-1] <= stopped_at
    sup.request_stop("again")  # one stop, one hold
    watcher.cancel()
    driver.cancel()
    await asyncio.gather(watcher, driver, return_exceptions=True)
    # The next run moves time again (the next episode).
    await clock.run(until_ns=stopped_at + period)
    assert clock.now_ns() >= stopped_at + period


async def test_camera_frame_and_6dof_rejection(world):
    frame = await world.camera.read()
    assert frame.image.shape == (48, 64, 3) and frame.image.dtype == np.uint8
    assert frame.t_ns == world.clock.now_ns()
    with pytest.raises(ValueError, match="4-DoF"):
        await world.arm.command_velocity(np.array([0, 0, 0, 0.1, 0, 0]))


async def test_every_episode_starts_at_the_same_clock_time(world):
    # An episode must not depend on what ran before it in the process: its stamps (and the
    # floats of seconds made from them) are the same whatever its place in a batch.
    from robotap.drivers.sim.devices import EPISODE_START_NS

    world.reset(1)
    t1 = world.clock.now_ns()
    await world.clock.run(until_ns=t1 + 2_500_000_000)
    world.reset(1)
    assert world.clock.now_ns() == t1 == EPISODE_START_NS
    await world.clock.run(until_ns=t1 + 100_000_000)
    assert world.clock.now_ns() - t1 == 100_000_000


async def test_force_noise_option():
    noisy = SimWorld.create(SimConfig(task="pick_place", seed=0, camera_width=32,
                                      camera_height=24, ft_noise_n=0.2))
    readings = []
    for _ in range(200):
        noisy.physics.step(5)
        readings.append((await noisy.force_torque.read())[0])
    r = np.array(readings)
    assert np.std(r[:, 2]) == pytest.approx(0.2, rel=0.2)
    assert abs(np.mean(r[:, 2])) < 0.05  # tared: noise around zero, not a bias


async def test_a_realtime_clock_left_idle_starts_its_next_run_on_the_wall_clock():
    """A real-time sim clock that nobody drove for a while (a plan was being built between
    teaching and the run) resumes at the wall clock's time, not behind it: otherwise the run
    would step physics flat out to catch up while the tracker works on the wall clock."""
    import time

    world = SimWorld.create(SimConfig(camera_width=64, camera_height=48))
    clock = world.clock
    clock.pace_realtime()
    before = clock.now_ns()
    time.sleep(0.4)  # idle: no run() steps the physics
    assert clock.now_ns() == before
    wall0 = time.monotonic_ns()
    woke = []

    async def sleeper():
        t = clock.now_ns()
        await clock.sleep_until(t + 200_000_000)
        woke.append((t, time.monotonic_ns()))

    task = asyncio.create_task(sleeper())
    await clock.run(until_ns=max(before, wall0) + 1_000_000_000)
    await task
    [(started, woke_wall)] = woke
    assert started >= wall0 - 5_000_000, (started - wall0) / 1e9  # re-anchored forward
    assert woke_wall - wall0 >= 190_000_000  # the 0.2 s sleep took 0.2 s of wall time
    assert clock.now_ns() >= before  # and time never went backwards
