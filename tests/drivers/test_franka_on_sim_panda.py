"""The real Franka driver (`FrankaArm`: twist expansion, caps, camera-to-tool conversion, the
dead-man hold, guiding mode) driving the simulated Panda through `SimPandaBackend`: camera
twists come out as camera motion on an arm with kinematics."""

import math

import msgspec
import numpy as np
import pytest

import robotap.sim  # noqa: F401  (headless GL before mujoco)
from robotap.drivers.frames import Extrinsics, matrix_to_quat
from robotap.drivers.franka.arm import FrankaArm
from robotap.drivers.franka.config import FrankaConfig
from robotap.drivers.protocols import Arm
from robotap.sim import assets, panda
from robotap.sim.config import SimConfig
from robotap.sim.physics import build_world
from robotap.sim.tasks import make_task

MISSING = assets.panda_missing()
pytestmark = pytest.mark.skipif(bool(MISSING), reason=MISSING)


def _rig(**franka):
    from robotap.drivers.sim.franka_backend import SimPandaBackend

    task = make_task("pick_place")
    ph = build_world(SimConfig(task="pick_place", robot="panda", camera_width=160,
                               camera_height=120), task.add_objects)
    task.reset(ph, 1000)
    backend = SimPandaBackend(ph)
    mount = backend.t_flange_camera()
    camera = Extrinsics(translation=mount[:3, 3].tolist(),
                        quaternion_wxyz=matrix_to_quat(mount[:3, :3]).tolist())
    config = FrankaConfig(camera=camera, realtime="ignore", **franka)
    return ph, backend, FrankaArm(config, backend)


def _camera_displacement(ph, before):
    """How far the camera moved, in the camera's axes at the start."""
    pos, _ = ph.ee_pose()
    return before[1].T @ (pos - before[0])


@pytest.mark.parametrize("twist, axis", [([0.04, 0, 0, 0], 0), ([0, 0.04, 0, 0], 1),
                                         ([0, 0, 0.04, 0], 2)])
async def test_camera_twists_move_the_camera_along_its_axes(twist, axis):
    ph, backend, arm = _rig()
    async with arm:
        assert isinstance(arm, Arm) and arm.dof == 4
        before = ph.ee_pose()
        for _ in range(10):  # 1 s of 10 Hz commands
            await arm.command_velocity(np.array(twist, dtype=float))
            backend.advance(0.1)
        await arm.stop()
        backend.advance(1.0)
        moved = _camera_displacement(ph, before)
    assert moved[axis] == pytest.approx(0.04, abs=0.003), moved
    others = np.delete(moved, axis)
    assert np.all(np.abs(others) < 0.002), moved


async def test_a_yaw_twist_turns_the_camera_about_its_optical_axis():
    ph, backend, arm = _rig()
    async with arm:
        p0, _ = ph.ee_pose()
        y0 = ph.ee_yaw()
        for _ in range(10):
            await arm.command_velocity(np.array([0.0, 0.0, 0.0, 0.2]))
            backend.advance(0.1)
        await arm.stop()
        backend.advance(1.0)
        # +wz about the optical axis (down) is clockwise seen from above: world yaw falls.
        assert ph.ee_yaw() - y0 == pytest.approx(-0.2, abs=0.02)
        # The camera turns about its own centre: the tool point swings, the lens stays.
        assert np.linalg.norm(ph.ee_pose()[0] - p0) < 0.003
        state = await arm.read()
        np.testing.assert_allclose(state.position, ph.ee_pose()[0] - np.array(
            panda.BASE_POS), atol=1e-9)  # the driver's camera pose, in the arm's base frame


async def test_the_driver_caps_speed_and_the_hold_stops_a_silent_arm():
    ph, backend, arm = _rig(max_linear_speed=0.1, hold_s=0.3)
    async with arm:
        before = ph.ee_pose()
        await arm.command_velocity(np.array([0.0, 0.0, 1.0, 0.0]))  # capped to 0.1 m/s
        assert arm.clipped == 1
        backend.advance(2.0)  # no further command: the hold ends the motion after 0.3 s
        moved = _camera_displacement(ph, before)
    assert moved[2] == pytest.approx(0.1 * 0.3, abs=0.006), moved
    first = backend.sent[0]  # the capped command (the stops come after it)
    assert first[1] == 0.3 and math.isclose(np.linalg.norm(first[0][:3]), 0.1, rel_tol=1e-6)


async def test_guiding_mode_through_the_driver():
    ph, backend, arm = _rig(teaching_axes=[True, True, True, False, False, True])
    async with arm:
        await arm.set_teaching(True)
        assert ph.controller.teaching
        with pytest.raises(Exception, match="teaching"):
            await arm.command_velocity(np.array([0.01, 0.0, 0.0, 0.0]))
        await arm.set_teaching(False)
        await arm.command_velocity(np.array([0.01, 0.0, 0.0, 0.0]))
        assert not ph.controller.teaching  # a motion takes the arm out of guiding mode


# --- the driver in a runtime episode (sim.arm_driver = "franka") -------------------------

def _world():
    from robotap.drivers.sim.devices import SimWorld

    return SimWorld.create(SimConfig(task="pick_place", robot="panda", camera_width=160,
                                     camera_height=120, arm_driver="franka"))


async def test_the_runtime_opens_the_real_driver_on_the_loop_and_stamps_sim_time(tmp_path):
    """open_resources gives the arm actor a FrankaArm to open; its binding calls run on the
    loop (no worker thread touches the physics between steps) and its states carry sim time;
    the hold ends a command that is not renewed, in sim time."""
    import threading

    from robotap.actor_registry import open_resources
    from robotap.config import RuntimeConfig

    world = _world()
    cfg = msgspec.convert({"sim": {"task": "pick_place", "robot": "panda",
                                   "camera_width": 160, "camera_height": 120,
                                   "arm_driver": "franka"}}, RuntimeConfig)
    res = open_resources(cfg, ["arm"], tmp_path, world=world)
    arm = res.arm
    assert isinstance(arm, FrankaArm) and res.to_open == [arm]
    seen = []
    poll = arm.backend.poll
    arm.backend.poll = lambda: (seen.append(threading.get_ident()), poll())[1]
    async with arm:
        ph = world.physics
        before = ph.ee_pose()
        await arm.command_velocity(np.array([0.0, 0.0, 0.05, 0.0]))
        world.clock.advance_to(world.clock.now_ns() + 2_000_000_000)  # no renewal for 2 s
        state = await arm.read()
    assert set(seen) == {threading.get_ident()}
    assert state.t_ns == world.clock.now_ns()
    moved = _camera_displacement(ph, before)
    # Held for hold_s = 0.3 s at 0.05 m/s, then to rest: ~15 mm, not the 100 mm of 2 s.
    assert moved[2] == pytest.approx(0.05 * 0.3, abs=0.004), moved


async def test_the_joint_limit_reflex_reaches_the_runtime_as_a_limit_fault():
    import mujoco

    from robotap.drivers.errors import ArmFault

    world = _world()
    from robotap.drivers.sim.franka_backend import franka_arm_on

    arm = franka_arm_on(world)
    ph = world.physics
    async with arm:
        await arm.command_velocity(np.array([0.01, 0.0, 0.0, 0.0]))
        c = ph.controller
        ph.data.qpos[c._qadr[3]] = c._range[3, 0] + 1e-4  # the elbow at its end
        mujoco.mj_forward(ph.model, ph.data)
        with pytest.raises(ArmFault, match="joint_position_limits_violation") as fault:
            await arm.command_velocity(np.array([0.01, 0.0, 0.0, 0.0]))
        assert fault.value.kind == "limit" and fault.value.recoverable
        assert np.all(c.command == 0.0)  # the reflex stopped it
        with pytest.raises(ArmFault):  # latched until recovered, as on the robot
            await arm.command_velocity(np.array([0.01, 0.0, 0.0, 0.0]))


async def test_the_collision_reflex_reaches_the_runtime_as_cartesian_reflex():
    from robotap.drivers.errors import ArmFault
    from robotap.drivers.sim.devices import SimWorld
    from robotap.drivers.sim.franka_backend import franka_arm_on

    world = SimWorld.create(SimConfig(task="pick_place", robot="panda", camera_width=160,
                                      camera_height=120, arm_driver="franka",
                                      collision_force_n=15.0))
    ph = world.physics
    ph.settle_and_tare()
    arm = franka_arm_on(world)
    async with arm:
        with pytest.raises(ArmFault, match="cartesian_reflex") as fault:
            for _ in range(120):  # down onto the table at 2 cm/s, 10 Hz, until the reflex
                await arm.command_velocity(np.array([0.0, 0.0, 0.02, 0.0]))
                ph.step(50)
        assert fault.value.kind == "reflex" and fault.value.recoverable
        assert np.all(ph.controller.command == 0.0)
        # Latched, as on the robot: the arm takes no motion until the error recovery.
        with pytest.raises(ArmFault):
            await arm.command_velocity(np.array([0.0, 0.0, -0.02, 0.0]))
        up = np.array([0.0, 0.0, -0.02, 0.0])
        ph.set_ee_velocity(up)
        assert np.all(ph.controller.command == 0.0)
        # The binding's recovery (the driver's `recover` polls first, and the fingers still
        # press 15 N on the table: on the robot too it would trip again at once).
        arm.backend.recover()
        ph.set_ee_velocity(up)  # away from the table: obeyed again
        np.testing.assert_array_equal(ph.controller.command, up)


def test_arm_driver_franka_needs_the_panda_and_leaves_demo_signatures_alone():
    from robotap.sim.demonstrator import generator_signature

    with pytest.raises(ValueError, match="sim.arm_driver = 'franka'.*sim.robot = 'panda'"):
        SimConfig(task="pick_place", arm_driver="franka")
    task = make_task("pick_place")
    cfg = dict(task="pick_place", robot="panda", camera_width=160, camera_height=120)
    a = build_world(SimConfig(**cfg), task.add_objects)
    b = build_world(SimConfig(**cfg, arm_driver="franka"), task.add_objects)
    assert generator_signature(a, "pick_place") == generator_signature(b, "pick_place")
    # Nor does the collision reflex (runtime commands only) change what a demo is.
    c = build_world(SimConfig(**cfg, collision_force_n=30.0), task.add_objects)
    assert generator_signature(a, "pick_place") == generator_signature(c, "pick_place")
