"""The Franka driver's binding (`drivers/franka/arm.FrankaBackend`) on the simulated Panda:
`FrankaArm(config, SimPandaBackend(physics))` runs the real driver (its twist expansion, caps,
camera-to-tool conversion and dead-man hold) against an arm with kinematics and dynamics,
which franky's own simulator is not here to do.

What franky does, and this does in its place:
- `send_velocity(twist, hold_s)`: the tool point's twist in base-parallel axes becomes the
  velocity of the Panda's impedance equilibrium (robotap/sim/panda.py), converted to the
  camera's twist with the arm's own kinematics; held for `hold_s` of simulated time, then
  zero (franky ramps to rest when no new motion comes).
- `tool_pose`, `tool_twist`: O_T_EE and the tool point's measured twist, from the model.
- `set_guiding`: the Panda's guiding mode with those axes free.
- `poll`: the joint-limit reflex. A joint at the end of its range stops the arm and raises
  `ControlException` with libfranka's `joint_position_limits_violation`, so the driver maps it
  (`franka/faults.arm_fault`) to the `ArmFault(kind="limit")` a real arm gives.

Time is the physics': `advance(seconds)` steps it in a test, the sim clock in a runtime
episode (`sim.arm_driver = "franka"`, where the driver runs its calls on the loop:
`FrankaArm(..., inline=True)`), and every run is the same.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from robotap.drivers.errors import ArmFault
from robotap.drivers.frames import Extrinsics, matrix_to_quat, transform
from robotap.drivers.franka.arm import FrankaArm
from robotap.drivers.franka.config import (
    PANDA_MAX_ANGULAR_SPEED,
    PANDA_MAX_LINEAR_SPEED,
    FrankaConfig,
)
from robotap.sim.physics import Physics

# franky's default end effector: the Franka Hand's TCP, 10.34 cm along the flange's z.
DEFAULT_F_T_EE = transform(np.eye(3), np.array([0.0, 0.0, 0.1034]))


class ControlException(RuntimeError):
    """Named as franky's, so the driver's fault mapping is the one a real arm goes through."""


class SimPandaBackend:
    """`FrankaBackend` over a `Physics` built with `sim.robot = "panda"`."""

    def __init__(self, physics: Physics, f_t_ee: np.ndarray = DEFAULT_F_T_EE) -> None:
        if physics.config.robot != "panda":
            raise ValueError(f"SimPandaBackend needs sim.robot = 'panda', not "
                             f"{physics.config.robot!r}")
        self.physics = physics
        self.f_t_ee = np.asarray(f_t_ee, dtype=float)
        m = physics.model
        self._flange = m.body("panda/panda_link8").id
        self._base = m.body("panda/panda_link0").id
        self.sent: list[tuple[np.ndarray, float]] = []
        self.connected = False

    # --- frames -----------------------------------------------------------------------------
    def _base_pose(self) -> tuple[np.ndarray, np.ndarray]:
        d = self.physics.data
        return d.xpos[self._base].copy(), d.xmat[self._base].reshape(3, 3).copy()

    def t_flange_camera(self) -> np.ndarray:
        """[4, 4] the camera's optical frame in the flange frame (the mount, from the model):
        what `[devices.franka] camera` says on the real arm."""
        d = self.physics.data
        pos, r_cam = self.physics.ee_pose()
        p_f, r_f = d.xpos[self._flange], d.xmat[self._flange].reshape(3, 3)
        return transform(r_f.T @ r_cam, r_f.T @ (pos - p_f))

    # --- FrankaBackend ----------------------------------------------------------------------
    def connect(self, config: FrankaConfig) -> None:
        self.connected = True

    def flange_to_tool(self) -> np.ndarray:
        return self.f_t_ee.copy()

    def velocity_limits(self) -> tuple[float, float]:
        return PANDA_MAX_LINEAR_SPEED, PANDA_MAX_ANGULAR_SPEED

    def tool_pose(self) -> np.ndarray:
        """O_T_EE [4, 4]: the tool frame in the robot's base frame."""
        d = self.physics.data
        p_b, r_b = self._base_pose()
        p_f, r_f = d.xpos[self._flange], d.xmat[self._flange].reshape(3, 3)
        t_base_flange = transform(r_b.T @ r_f, r_b.T @ (p_f - p_b))
        return t_base_flange @ self.f_t_ee

    def _tool_point_world(self) -> np.ndarray:
        d = self.physics.data
        r_f = d.xmat[self._flange].reshape(3, 3)
        return d.xpos[self._flange] + r_f @ self.f_t_ee[:3, 3]

    def tool_twist(self) -> np.ndarray:
        """[6] the tool point's measured twist (linear, angular) in base-parallel axes."""
        vel = np.zeros(6)  # [angular, linear] at the flange body's origin, world axes
        mujoco.mj_objectVelocity(self.physics.model, self.physics.data, mujoco.mjtObj.mjOBJ_BODY,
                                 self._flange, vel, 0)
        w, v_flange = vel[:3], vel[3:]
        lever = self._tool_point_world() - self.physics.data.xpos[self._flange]
        _, r_b = self._base_pose()
        return np.concatenate([r_b.T @ (v_flange + np.cross(w, lever)), r_b.T @ w])

    def send_velocity(self, twist_base: np.ndarray, hold_s: float) -> None:
        twist = np.asarray(twist_base, dtype=float)
        if twist.shape != (6,) or not np.all(np.isfinite(twist)):
            raise ArmFault("sim panda", f"refused twist {twist!r}", "command", True)
        _, r_b = self._base_pose()
        v_tool, w = r_b @ twist[:3], r_b @ twist[3:]
        p_cam, r_cam = self.physics.ee_pose()
        v_cam = v_tool + np.cross(w, p_cam - self._tool_point_world())
        v_c, w_c = r_cam.T @ v_cam, r_cam.T @ w
        if np.hypot(w_c[0], w_c[1]) > 1e-6:
            raise ArmFault("sim panda", f"the simulated Panda holds the camera level: no roll "
                           f"or pitch rate ({w_c[:2]!r} rad/s)", "command", True)
        if self.physics.controller.teaching:
            self.physics.set_teaching(False)
        self.physics.watch_collisions()
        self.physics.set_ee_velocity(np.array([*v_c, w_c[2]]))
        self.physics.hold_velocity_until(self.physics.time_ns + round(hold_s * 1e9))
        self.sent.append((twist.copy(), float(hold_s)))

    def poll(self) -> None:
        reflex = self.physics.reflex()
        if reflex is not None:
            # The reflex: the robot stops itself, then the binding reports why.
            self.physics.set_ee_velocity(np.zeros(4))
            name, why = reflex
            raise ControlException(f"Motion aborted by reflex! [{name}] ({why})")

    def recover(self) -> None:
        # As `recover_from_errors` on the real arm: a collision reflex no longer holds it.
        self.physics.recover_from_reflex()

    def set_guiding(self, axes: list[bool], elbow: bool) -> None:
        self.physics.controller.set_guiding_axes(tuple(bool(a) for a in axes))
        self.physics.set_teaching(True)

    def close(self) -> None:
        self.connected = False

    # --- simulated time ---------------------------------------------------------------------
    def advance(self, seconds: float) -> None:
        """Step the physics `seconds` (whole physics steps); the physics ends the held twist
        at its `hold_s`, as franky does when no new motion comes."""
        ph = self.physics
        ph.step_until(ph.time_ns + round(seconds * 1e9))


def franka_arm_on(world: Any) -> FrankaArm:
    """The real Franka driver on `world`'s simulated Panda (a `drivers.sim.SimWorld`), stamped
    with its clock and running its binding calls on the loop; `async with` connects it. Its
    camera mount is the model's, as `[devices.franka] camera` gives it on the robot."""
    backend = SimPandaBackend(world.physics)
    mount = backend.t_flange_camera()
    config = FrankaConfig(
        host="simulated", camera=Extrinsics(translation=mount[:3, 3].tolist(),
                                            quaternion_wxyz=matrix_to_quat(mount[:3, :3]).tolist()),
        realtime="ignore", teaching_axes=list(world.physics.config.teaching_axes))
    return FrankaArm(config, backend, inline=True, clock_ns=world.clock.now_ns)
