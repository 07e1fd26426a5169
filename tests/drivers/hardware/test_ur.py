"""UR driver without a robot: pose conversion, speedL twist, safety-mode mapping, fault
latching and freedrive on a fake ur-rtde backend."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from robotap.drivers.errors import ArmFault
from robotap.drivers.frames import matrix_to_quat, quat_to_matrix, transform
from robotap.drivers.franka import Extrinsics
from robotap.drivers.protocols import Arm
from robotap.drivers.ur import URArm, URConfig
from robotap.drivers.ur.arm import pose_to_matrix, rotation_vector_to_matrix
from robotap.drivers.ur.faults import safety_fault, ur_fault

DOWN = np.diag([1.0, -1.0, -1.0])


def test_rotation_vectors() -> None:
    np.testing.assert_allclose(rotation_vector_to_matrix(np.array([np.pi, 0, 0])), DOWN,
                               atol=1e-12)
    rv = np.array([0.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(rotation_vector_to_matrix(rv), [[0, -1, 0], [1, 0, 0], [0, 0, 1]],
                               atol=1e-12)
    rng = np.random.default_rng(2)
    for _ in range(10):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0, np.pi)
        q = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])
        np.testing.assert_allclose(rotation_vector_to_matrix(angle * axis), quat_to_matrix(q),
                                   atol=1e-12)
    t = pose_to_matrix([0.1, 0.2, 0.3, np.pi, 0, 0])
    np.testing.assert_allclose(t[:3, 3], [0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="6 entries"):
        pose_to_matrix([0.0] * 5)


def test_safety_modes_map_to_faults() -> None:
    assert safety_fault(1, "ur") is None and safety_fault(2, "ur") is None
    stop = safety_fault(3, "ur at 10.0.0.2")
    assert stop is not None and stop.kind == "reflex" and stop.recoverable
    assert "protective stop" in str(stop) and "pendant" in str(stop)
    estop = safety_fault(7, "ur")
    assert estop is not None and estop.kind == "robot_mode" and not estop.recoverable
    assert "safety mode 42" in str(safety_fault(42, "ur"))
    lost = ur_fault(RuntimeError("RTDE connection lost"), "ur")
    assert lost.kind == "connection" and not lost.recoverable


class FakeRtde:
    def __init__(self) -> None:
        self.speeds: list[np.ndarray] = []
        self.stops = 0
        self.pose = transform(DOWN, np.array([0.4, -0.1, 0.3]))
        self.speed = np.zeros(6)
        self.safety_mode = 1
        self.teach: list[bool] = []
        self.threads: set[int] = set()

    def connect(self, config: URConfig) -> None:
        self.threads.add(threading.get_ident())

    def tool_pose(self) -> np.ndarray:
        return self.pose

    def tool_twist(self) -> np.ndarray:
        return self.speed

    def send_velocity(self, twist_base: np.ndarray) -> None:
        self.threads.add(threading.get_ident())
        self.speeds.append(twist_base.copy())

    def stop(self) -> None:
        self.stops += 1

    def poll(self) -> None:
        fault = safety_fault(self.safety_mode, "fake")
        if fault is not None:
            raise fault

    def set_teaching(self, enabled: bool) -> None:
        self.teach.append(enabled)

    def close(self) -> None:
        pass


def ur_config(**kw: object) -> URConfig:
    # Camera 6 cm along the flange's y, turned 180 degrees about the flange z.
    return URConfig(camera=Extrinsics(translation=[0.0, 0.06, 0.0],
                                      quaternion_wxyz=[0.0, 0.0, 0.0, 1.0]), **kw)


async def test_speedl_gets_the_base_twist_of_the_camera_command() -> None:
    backend = FakeRtde()
    async with URArm(ur_config(max_linear_speed=0.1), backend) as arm:
        assert isinstance(arm, Arm)
        await arm.command_velocity(np.array([0.05, 0.0, 0.0, 0.0]))
        # camera x = -flange x; flange x = base x (DOWN): image-right is base -x.
        np.testing.assert_allclose(backend.speeds[-1], [-0.05, 0, 0, 0, 0, 0], atol=1e-12)
        await arm.command_velocity(np.array([0.0, 0.0, 0.0, 1.0]))  # spin about the lens
        # The flange orbits the camera: it sits 6 cm from it along -flange y = +base y.
        np.testing.assert_allclose(backend.speeds[-1][3:], [0, 0, -0.6], atol=1e-12)
        np.testing.assert_allclose(backend.speeds[-1][:3], [0.036, 0, 0], atol=1e-12)
        assert arm.clipped == 1  # 1 rad/s > 0.6
        state = await arm.read()
        np.testing.assert_allclose(state.position, [0.4, -0.16, 0.3], atol=1e-12)
        r_base_cam = DOWN @ np.diag([-1.0, -1.0, 1.0])
        np.testing.assert_allclose(state.quaternion, matrix_to_quat(r_base_cam), atol=1e-12)
    assert threading.get_ident() not in backend.threads
    assert backend.stops == 1  # disconnect stops the arm


async def test_a_protective_stop_latches_until_released() -> None:
    backend = FakeRtde()
    async with URArm(ur_config(), backend) as arm:
        backend.safety_mode = 3
        with pytest.raises(ArmFault, match="protective stop") as info:
            await arm.command_velocity(np.array([0.01, 0, 0, 0]))
        assert info.value.kind == "reflex" and str(info.value).startswith("ur at")
        backend.safety_mode = 1
        with pytest.raises(ArmFault, match="protective stop"):
            await arm.command_velocity(np.array([0.01, 0, 0, 0]))  # still latched
        await arm.stop()
        assert backend.stops == 0
        await arm.release()
        await arm.command_velocity(np.array([0.01, 0, 0, 0]))
        assert len(backend.speeds) == 1


async def test_freedrive_for_demos() -> None:
    backend = FakeRtde()
    async with URArm(ur_config(), backend) as arm:
        await arm.set_teaching(True)
        assert backend.teach == [True] and backend.stops == 1
        with pytest.raises(ArmFault, match="freedrive"):
            await arm.command_velocity(np.array([0.01, 0, 0, 0]))
        await arm.read()
        await arm.set_teaching(False)
        assert backend.teach == [True, False]
        await arm.command_velocity(np.array([0.01, 0, 0, 0]))


async def test_no_robot_at_the_address_is_a_connection_fault() -> None:
    pytest.importorskip("rtde_control")
    arm = URArm(URConfig(host="127.0.0.254"), call_timeout_s=5.0)
    with pytest.raises(ArmFault) as info:
        await arm.connect()
    assert info.value.kind == "connection"
    await arm.disconnect()
