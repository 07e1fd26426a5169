"""Franka driver without a robot: frame conversion, limits, error mapping, the worker-thread
discipline and fault latching (fake backend); franky's own classes where installed."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest

from robotap import messages as m
from robotap.drivers.errors import ArmFault, protective_stop
from robotap.drivers.frames import (
    base_twist_to_camera,
    camera_twist_to_base,
    expand_twist,
    limit_twist,
    matrix_to_quat,
    quat_to_matrix,
    transform,
)
from robotap.drivers.franka import Extrinsics, FrankaArm, FrankaConfig
from robotap.drivers.franka.faults import arm_fault, error_flags
from robotap.drivers.protocols import Arm
from robotap.drivers.state_watch import FrozenStateWatch

DOWN = np.diag([1.0, -1.0, -1.0])  # tool z pointing at the table (Franka's home pose)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return quat_to_matrix(q / np.linalg.norm(q))


def test_expand_twist_shapes_and_rejections() -> None:
    np.testing.assert_array_equal(expand_twist(np.array([1, 2, 3, 4]), 4), [1, 2, 3, 0, 0, 4])
    np.testing.assert_array_equal(expand_twist(np.arange(6.0), 6), np.arange(6.0))
    with pytest.raises(ValueError, match="non-finite"):
        expand_twist(np.array([0, np.nan, 0, 0]), 4)
    with pytest.raises(ValueError, match="wx, wy must be 0"):
        expand_twist(np.array([0, 0, 0, 0.1, 0, 0]), 4)
    with pytest.raises(ValueError, match="shape"):
        expand_twist(np.zeros(3), 4)


def test_limit_twist_scales_uniformly_and_keeps_direction() -> None:
    twist = np.array([0.3, 0.4, 0.0, 0.0, 0.0, 0.2])  # |v| = 0.5 m/s
    limited, s = limit_twist(twist, max_linear=0.1, max_angular=1.0)
    assert s == pytest.approx(0.2)
    assert np.linalg.norm(limited[:3]) == pytest.approx(0.1)
    np.testing.assert_allclose(limited / np.linalg.norm(limited), twist / np.linalg.norm(twist))
    limited, s = limit_twist(twist, max_linear=1.0, max_angular=0.05)
    assert s == pytest.approx(0.25) and limited[5] == pytest.approx(0.05)
    same, s = limit_twist(twist, 1.0, 1.0)
    assert s == 1.0 and np.array_equal(same, twist)


def test_camera_twist_to_base_by_hand() -> None:
    # Camera 5 cm along the tool's x, same axes as the tool; tool looking down.
    t_tool_cam = transform(np.eye(3), np.array([0.05, 0.0, 0.0]))
    forward = camera_twist_to_base(np.array([0, 0, 0.1, 0, 0, 0]), DOWN, t_tool_cam)
    np.testing.assert_allclose(forward, [0, 0, -0.1, 0, 0, 0])  # optical axis = down
    right = camera_twist_to_base(np.array([0.1, 0, 0, 0, 0, 0]), DOWN, t_tool_cam)
    np.testing.assert_allclose(right, [0.1, 0, 0, 0, 0, 0])
    down_in_image = camera_twist_to_base(np.array([0, 0.1, 0, 0, 0, 0]), DOWN, t_tool_cam)
    np.testing.assert_allclose(down_in_image, [0, -0.1, 0, 0, 0, 0])
    # Spinning about the optical axis keeps the camera still: the tool point 5 cm away orbits.
    spin = camera_twist_to_base(np.array([0, 0, 0, 0, 0, 1.0]), DOWN, t_tool_cam)
    np.testing.assert_allclose(spin, [0, 0.05, 0, 0, 0, -1.0], atol=1e-12)


def test_camera_twist_round_trip_and_rigid_body_consistency() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        r_base_tool = random_rotation(rng)
        t_tool_cam = transform(random_rotation(rng), rng.normal(scale=0.1, size=3))
        twist_cam = rng.normal(size=6)
        base = camera_twist_to_base(twist_cam, r_base_tool, t_tool_cam)
        np.testing.assert_allclose(base_twist_to_camera(base, r_base_tool, t_tool_cam),
                                   twist_cam, atol=1e-12)
        # Finite difference: move the tool by the base twist for dt; the camera origin must
        # move by R_base_cam v_cam dt (to first order).
        dt = 1e-6
        w, v = base[3:], base[:3]
        p_tool = rng.normal(size=3)
        r_next = (np.eye(3) + dt * np.cross(np.eye(3), w)) @ r_base_tool
        cam_before = p_tool + r_base_tool @ t_tool_cam[:3, 3]
        cam_after = p_tool + v * dt + r_next @ t_tool_cam[:3, 3]
        expected = r_base_tool @ t_tool_cam[:3, :3] @ twist_cam[:3]
        np.testing.assert_allclose((cam_after - cam_before) / dt, expected, atol=1e-5)


def test_quaternions_and_extrinsics() -> None:
    rng = np.random.default_rng(1)
    for _ in range(10):
        r = random_rotation(rng)
        np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(r)), r, atol=1e-12)
    assert matrix_to_quat(np.eye(3)).tolist() == [1, 0, 0, 0]
    ext = Extrinsics(translation=[0.0, 0.07, 0.02], quaternion_wxyz=[0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(ext.matrix()[:3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-12)
    with pytest.raises(ValueError, match="not a unit quaternion"):
        Extrinsics(quaternion_wxyz=[1.0, 1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="cartesian_stiffness"):
        FrankaConfig(cartesian_stiffness=[5000.0, 10, 10, 10, 10, 10])


# -- error mapping ------------------------------------------------------------------------
class ControlException(Exception):
    pass


class NetworkException(Exception):
    pass


class CommandException(Exception):
    pass


class RealtimeException(Exception):
    pass


def test_error_mapping_gives_kind_and_reason() -> None:
    dev = "franka at 172.16.0.2"
    reflex = arm_fault(ControlException(
        'libfranka: Move command aborted: motion aborted by reflex! ["cartesian_reflex"] '
        'control_command_success_rate: 0.98'), dev)
    assert (reflex.kind, reflex.recoverable) == ("reflex", True)
    assert "cartesian_reflex" in reflex.reason and "collision" in reflex.reason
    assert str(reflex).startswith(dev)
    comm = arm_fault(ControlException(
        'libfranka: Move command aborted: motion aborted by reflex! '
        '["communication_constraints_violation"]'), dev)
    assert comm.kind == "communication" and "1 kHz" in comm.reason
    both = arm_fault(ControlException('["joint_position_limits_violation", "joint_reflex"]'), dev)
    assert both.kind == "limit" and "joint_reflex" in both.reason
    net = arm_fault(NetworkException("libfranka: UDP receive: Timeout"), dev)
    assert (net.kind, net.recoverable) == ("connection", False) and "FCI" in net.reason
    cmd = arm_fault(CommandException("libfranka: Move command rejected: command not possible "
                                     "in the current mode (\"Reflex\")!"), dev)
    assert cmd.kind == "reflex"
    user = arm_fault(CommandException("libfranka: command rejected: User Stop pressed"), dev)
    assert user.kind == "robot_mode"
    rt = arm_fault(RealtimeException("libfranka: unable to set realtime scheduling"), dev)
    assert "PREEMPT_RT" in rt.reason
    assert arm_fault(RuntimeError("boom"), dev).kind == "unknown"
    assert arm_fault(reflex, dev) is reflex
    assert error_flags("a joint_reflex and a cartesian_reflex, joint_reflex") == \
        ["joint_reflex", "cartesian_reflex"]
    stop = protective_stop(reflex, "arm", 123)
    assert isinstance(stop, m.ProtectiveStop) and stop.engaged and "cartesian_reflex" in stop.reason


def test_frozen_state_watch() -> None:
    watch = FrozenStateWatch(timeout_s=0.3)
    assert watch.frozen_for(100, 10.0) is None
    assert watch.frozen_for(100, 10.2) is None  # same robot time, not long enough
    assert watch.frozen_for(200, 10.25) is None  # advanced: healthy
    assert watch.frozen_for(200, 10.5) is None
    assert watch.frozen_for(200, 10.6) == pytest.approx(0.35)
    assert watch.frozen_for(201, 10.7) is None
    relabelled = arm_fault(ArmFault("172.16.0.2", "x", "communication"), "franka at 172.16.0.2")
    assert relabelled.device == "franka at 172.16.0.2" and relabelled.kind == "communication"


def test_error_mapping_with_frankys_own_exceptions() -> None:
    franky = pytest.importorskip("franky")
    fault = arm_fault(franky.ControlException(
        'libfranka: Move command aborted: motion aborted by reflex! ["cartesian_reflex"]'), "f")
    assert fault.kind == "reflex"
    assert arm_fault(franky.NetworkException("libfranka: Connection timeout"), "f").kind == \
        "connection"


async def test_no_robot_at_the_address_is_a_connection_fault() -> None:
    pytest.importorskip("franky")
    arm = FrankaArm(FrankaConfig(host="127.0.0.254", realtime="ignore"), call_timeout_s=5.0)
    with pytest.raises(ArmFault, match="connection to the robot failed") as info:
        await arm.connect()
    assert info.value.kind == "connection" and not info.value.recoverable
    assert "127.0.0.254" in str(info.value)


# -- the driver on a fake backend ---------------------------------------------------------
class FakeBackend:
    def __init__(self) -> None:
        self.sent: list[tuple[np.ndarray, float]] = []
        self.threads: set[int] = set()
        self.pose = transform(DOWN, np.array([0.5, 0.0, 0.4]))
        self.twist = np.zeros(6)
        self.f_t_tool = transform(np.eye(3), np.array([0.0, 0.0, 0.1034]))
        self.error: Exception | None = None
        self.guiding: tuple[list[bool], bool] | None = None
        self.recovered = 0
        self.delay_s = 0.0

    def _touch(self) -> None:
        self.threads.add(threading.get_ident())

    def connect(self, config: FrankaConfig) -> None:
        self._touch()

    def flange_to_tool(self) -> np.ndarray:
        return self.f_t_tool

    def velocity_limits(self) -> tuple[float, float]:
        return 1.7, 2.5  # the Panda's Cartesian limits

    def tool_pose(self) -> np.ndarray:
        return self.pose

    def tool_twist(self) -> np.ndarray:
        return self.twist

    def send_velocity(self, twist_base: np.ndarray, hold_s: float) -> None:
        self._touch()
        time.sleep(self.delay_s)
        self.sent.append((twist_base.copy(), hold_s))

    def poll(self) -> None:
        if self.error is not None:
            raise self.error

    def recover(self) -> None:
        self.recovered += 1
        self.error = None

    def set_guiding(self, axes: list[bool], elbow: bool) -> None:
        self.guiding = (axes, elbow)

    def close(self) -> None:
        pass


def franka_config(**kw: object) -> FrankaConfig:
    # Camera 10 cm beyond the flange along its z, looking along it (same axes as the flange).
    return FrankaConfig(camera=Extrinsics(translation=[0.0, 0.0, 0.1]), **kw)


async def test_commands_are_converted_limited_and_sent_off_the_loop() -> None:
    backend = FakeBackend()
    async with FrankaArm(franka_config(max_linear_speed=0.1, hold_s=0.25), backend) as arm:
        assert isinstance(arm, Arm) and arm.dof == 4
        # The camera sits 0.1 - 0.1034 m along the tool z from the tool point.
        np.testing.assert_allclose(arm.t_tool_cam[:3, 3], [0, 0, -0.0034], atol=1e-12)
        await arm.command_velocity(np.array([0.0, 0.0, 0.05, 0.0]))
        twist, hold = backend.sent[-1]
        np.testing.assert_allclose(twist, [0, 0, -0.05, 0, 0, 0])  # forward = down
        assert hold == 0.25
        await arm.command_velocity(np.array([0.3, 0.0, 0.0, 0.0]))  # 3x the cap
        np.testing.assert_allclose(backend.sent[-1][0][:3], [0.1, 0, 0])
        assert arm.clipped == 1 and arm.commands == 2
        # Robot limits x dynamics factor (0.1): 2.5 rad/s -> 0.25 rad/s, under the config's 0.6.
        assert (arm.max_linear_speed, arm.max_angular_speed) == (0.1, pytest.approx(0.25))
        await arm.command_velocity(np.array([0.0, 0.0, 0.0, 0.5]))
        assert backend.sent[-1][0][5] == pytest.approx(-0.25) and arm.clipped == 2
        await arm.stop()
        np.testing.assert_array_equal(backend.sent[-1][0], np.zeros(6))
    assert threading.get_ident() not in backend.threads and len(backend.threads) == 1


async def test_read_reports_the_camera_pose_and_velocity() -> None:
    backend = FakeBackend()
    backend.twist = np.array([0.0, 0.0, -0.02, 0.0, 0.0, 0.0])  # tool moving down
    async with FrankaArm(franka_config(), backend) as arm:
        state = await arm.read()
    np.testing.assert_allclose(state.position, [0.5, 0.0, 0.4 - 0.0034 * -1], atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(state.quaternion), DOWN, atol=1e-12)
    np.testing.assert_allclose(state.velocity, [0, 0, 0.02, 0, 0, 0], atol=1e-12)  # forward
    assert abs(time.monotonic_ns() - state.t_ns) < 1e9


async def test_a_reflex_latches_a_fault_until_recovery() -> None:
    backend = FakeBackend()
    async with FrankaArm(franka_config(), backend) as arm:
        await arm.command_velocity(np.array([0.01, 0, 0, 0]))
        backend.error = ControlException('motion aborted by reflex! ["cartesian_reflex"]')
        with pytest.raises(ArmFault, match="cartesian_reflex") as info:
            await arm.command_velocity(np.array([0.01, 0, 0, 0]))
        assert info.value.kind == "reflex" and arm.fault is info.value
        sent = len(backend.sent)
        with pytest.raises(ArmFault, match="cartesian_reflex"):
            await arm.command_velocity(np.array([0.01, 0, 0, 0]))
        await arm.stop()  # the robot stopped itself: no raise, nothing sent
        assert len(backend.sent) == sent
        await arm.recover()
        assert backend.recovered == 1 and arm.fault is None
        await arm.command_velocity(np.array([0.01, 0, 0, 0]))
        assert len(backend.sent) == sent + 1


async def test_a_stuck_binding_call_becomes_a_fault_without_blocking_the_loop() -> None:
    backend = FakeBackend()
    arm = FrankaArm(franka_config(), backend, call_timeout_s=0.2)
    await arm.connect()
    backend.delay_s = 1.5
    ticks = 0

    async def ticker() -> None:
        nonlocal ticks
        while True:
            ticks += 1
            await asyncio.sleep(0.01)

    task = asyncio.create_task(ticker())
    t0 = time.monotonic()
    with pytest.raises(ArmFault, match="did not return within 0.2 s") as info:
        await arm.command_velocity(np.array([0.01, 0, 0, 0]))
    assert time.monotonic() - t0 < 1.0
    assert info.value.kind == "connection"
    assert ticks >= 3  # the event loop kept running
    task.cancel()
    await asyncio.sleep(1.5)  # let the stuck call end before the worker closes
    await arm.disconnect()


async def test_bad_commands_are_value_errors_not_faults() -> None:
    async with FrankaArm(franka_config(), FakeBackend()) as arm:
        with pytest.raises(ValueError, match="non-finite"):
            await arm.command_velocity(np.array([np.inf, 0, 0, 0]))
        assert arm.fault is None


async def test_teaching_mode_frees_the_arm_and_refuses_commands() -> None:
    backend = FakeBackend()
    cfg = franka_config(teaching_axes=[True, True, True, False, False, True])
    async with FrankaArm(cfg, backend) as arm:
        await arm.set_teaching(True)
        assert backend.guiding == ([True, True, True, False, False, True], True)
        np.testing.assert_array_equal(backend.sent[-1][0], np.zeros(6))  # stopped first
        with pytest.raises(ArmFault, match="teaching mode"):
            await arm.command_velocity(np.array([0.01, 0, 0, 0]))
        await arm.read()  # poses are still recorded during a demo
        await arm.set_teaching(False)
        await arm.command_velocity(np.array([0.01, 0, 0, 0]))
