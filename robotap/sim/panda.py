"""The simulated Franka Panda: Franka's arm model (robotap/sim/assets.py) on the table's edge,
carrying the same gripper, F/T sensor and wrist camera as the gantry (`robot.add_gripper`),
driven by joint torques from a Cartesian impedance controller as on the real arm.

Frames are the gantry's (robotap/sim/robot.py): the EE frame is the camera's optical frame,
R_world_ee = Rz(yaw) @ diag(1, -1, -1) with the camera looking straight down; the 4-DoF
command [vx, vy, vz, wz] moves an equilibrium pose (position and yaw; roll and pitch held
level) that the impedance pulls the camera towards.

Teaching (`set_teaching`): Franka's guiding mode, the arm free but for its compensated
weight and joint friction, moved by a simulated hand on the cuff: a force and torque at the
camera from a spring-damper towards where the person means the camera to be (the same
integrated command), so what the arm does is what a hand pushing it makes it do.

Control, every physics step (the real arm's loop runs at 1 kHz, this one at the physics
rate, 500 Hz by default):
- the command is limited as the Franka driver limits it (drivers/franka/config.py: speed caps,
  and acceleration at `relative_dynamics_factor` of the Panda's Cartesian limits), then
  integrated into the equilibrium pose, leashed to within `LEASH_M` / `LEASH_RAD` of the
  camera's actual pose (a blocked arm presses with at most K * leash, as the gantry);
- wrench F = K e - D v at the camera, with e the pose error, v the camera's twist and
  D = 2 sqrt(K Lambda) per axis (Lambda: the operational-space inertia, so the loop is
  critically damped whatever the posture). As in Franka's Cartesian impedance controller the
  damper acts on the measured velocity alone: the arm trails a moving equilibrium by D v / K
  (~1 cm at 0.15 m/s), and a blocked arm presses with K e only. A damper on the velocity
  error would add D v_eq to the contact force: 4 N at 20 mm/s, measured as a 5 Hz chatter of
  the press controller on press_slide's board;
- tau = J^T F + N^T tau_posture, N the dynamically consistent nullspace projector, so the
  redundant joint (the elbow) is pulled towards a posture away from the joint limits without
  moving the camera; near a singularity Lambda comes from a damped inverse;
- clipped to the Panda's joint torque limits. Gravity of the arm's own links is compensated
  by the model (gravcomp), as the Franka's controller does.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from robotap.sim import assets, robot

ARM_JOINTS = tuple(f"panda/panda_joint{i}" for i in range(1, 8))
# Franka's datasheet: joint torque limits (N m).
TORQUE_LIMITS = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
# The base behind the table's -x edge, facing +x: the tasks' spawn area (|x| <= 0.15,
# |y| <= 0.1) is 0.375-0.675 m in front of it. With the camera looking down 0.15-0.3 m above
# the table the elbow reaches from 0.30 m (joint 4 folded to its end closer in) to 0.75 m
# (inverse kinematics, `teleport`), so this centres that band on the spawn area with 7.5 cm
# to spare each side. At 0.45 m the near edge was at the band's end: 9 of 20 press_slide
# episodes folded the elbow to its limit approaching a board near the base.
BASE_POS = (-0.525, 0.0, 0.0)
# The posture the nullspace term pulls towards (elbow up, wrist over the table), and where
# inverse kinematics starts. Joint 7 sits mid-range here so the yaw can turn either way.
POSTURE = np.array([0.0, -0.2, 0.0, -2.0, 0.0, 1.8, 0.0])

# Cartesian impedance (the Franka driver's defaults: drivers/franka/config.py).
STIFFNESS = np.array([2000.0, 2000.0, 2000.0, 200.0, 200.0, 200.0])
DAMPING_RATIO = 1.0
# Teaching (Franka's guiding mode): the motors only hold the arm's weight (the model's
# gravity compensation) and a person's hand on the cuff moves it. The hand is modelled as a
# person's arm is: a spring-damper (N/m, N m/rad; critically damped on the arm's inertia)
# pulling the camera towards where the person means it to be, softer than the controller.
HAND_STIFFNESS = np.array([400.0, 400.0, 400.0, 12.0, 12.0, 12.0])
HAND_DAMPING_RATIO = 1.0  # 2 and 3 made hand-taught presses worse (fewer demos pass)
POSTURE_STIFFNESS = 8.0  # N m/rad
POSTURE_DAMPING = 1.5  # N m s/rad
# A joint this close to an end of its range trips the limit reflex (the real arm stops with
# joint_position_limits_violation, drivers/franka/faults.py). Inside the 1 mrad that
# `teleport` keeps a reset pose from the ends.
LIMIT_MARGIN_RAD = 5e-4
LEASH_M = robot.LEASH_M
LEASH_RAD = robot.LEASH_RAD
# The Panda's Cartesian limits (Franka "Robot and interface specifications"): m/s^2 and
# rad/s^2; the driver lets the trajectory generator use `relative_dynamics_factor` of them.
PANDA_MAX_LINEAR_ACCEL = 13.0
PANDA_MAX_ANGULAR_ACCEL = 25.0
# The Franka driver's defaults (drivers/franka/config.py; tests/sim/test_panda.py holds them
# equal): speed caps (m/s, rad/s) and the share of the robot's dynamics limits it lets the
# trajectory generator use.
MAX_LINEAR_SPEED = 0.15
MAX_ANGULAR_SPEED = 0.6
RELATIVE_DYNAMICS_FACTOR = 0.1
# The Panda's Cartesian velocity limits (drivers/franka/config.py): the driver caps at
# min(its cap, the robot's limit x the dynamics factor), 0.15 m/s and 0.25 rad/s by default.
PANDA_MAX_LINEAR_SPEED = 1.7
PANDA_MAX_ANGULAR_SPEED = 2.5
# Bump when the arm's control changes what a demo taught on it shows (the demo cache keys on
# it: robotap/sim/demonstrator.generator_signature). 2: the driver's effective yaw cap.
CONTROL_REVISION = 2


def driver_caps() -> tuple[float, float]:
    """(m/s, rad/s) the Franka driver lets through with its default config (FrankaArm's
    `_connect`: its caps, and the robot's limits times the dynamics factor)."""
    return (min(MAX_LINEAR_SPEED, PANDA_MAX_LINEAR_SPEED * RELATIVE_DYNAMICS_FACTOR),
            min(MAX_ANGULAR_SPEED, PANDA_MAX_ANGULAR_SPEED * RELATIVE_DYNAMICS_FACTOR))
# The Jacobian, the operational-space inertia and the nullspace projector change only as
# the posture does: they are recomputed every this many physics steps (100 Hz at 2 ms), the
# errors and velocities they multiply every step. They cost 5x the rest of the step in
# Python and move < 1 % in 10 ms at the arm's speeds.
DYNAMICS_EVERY = 5
_FLIP = np.array([1.0, -1.0, -1.0])


def add_panda(spec: mujoco.MjSpec, finger_material: str, body_material: str,
              camera_fovy_deg: float = 58.0) -> None:
    """Add the Panda (its links as visual meshes under the `panda/` prefix), its 7 joint
    torque motors, and the gripper / sensor / camera payload on its flange."""
    folder = assets.panda_dir()
    arm = mujoco.MjSpec.from_file(str(folder / "panda.xml"))
    for mesh in arm.meshes:
        mesh.file = str(folder / mesh.file)
    for texture in arm.textures:
        texture.file = str(folder / texture.file)
    for geom in arm.geoms:
        # The links only show: the tasks happen below the flange, and 126k-triangle convex
        # hulls would cost compile time for collisions that do not occur there.
        geom.contype = 0
        geom.conaffinity = 0
    frame = spec.worldbody.add_frame(pos=list(BASE_POS))
    frame.attach_body(arm.body("panda_link0"), "panda/", "")
    flange = spec.body("panda/panda_link8")
    # The payload's z is the flange's -z (the flange's z points out of the arm, down at the
    # table); x along the flange's x turned so yaw 0 is at joint 7's mid-range (POSTURE).
    robot.add_gripper(spec, flange, finger_material, body_material, camera_fovy_deg,
                      quat=(0.0, 1.0, 0.0, 0.0))
    for name, limit in zip(ARM_JOINTS, TORQUE_LIMITS, strict=True):
        a = spec.add_actuator(name=f"{name}_motor", target=name,
                              trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.ctrlrange = [-limit, limit]
    robot.add_gripper_drive(spec)


def _rotvec_from(e00: float, e11: float, e22: float, ax: float, ay: float, az: float
                 ) -> tuple[float, float, float]:
    """Rotation vector of a rotation matrix given its diagonal and (e21 - e12, e02 - e20,
    e10 - e01); scalar Python, for the per-step controller."""
    cos = max(-1.0, min(1.0, (e00 + e11 + e22 - 1.0) / 2.0))
    angle = math.acos(cos)
    sin = math.sin(angle)
    k = 0.5 if sin < 1e-9 else angle / (2.0 * sin)
    return ax * k, ay * k, az * k


def orientation_error(yaw: float, cam_xmat: tuple[float, ...]) -> tuple[float, float, float]:
    """The rotation vector (world axes) that turns the camera onto the level pose at `yaw`:
    rotvec(R_d R^T), R_d = Rz(yaw) diag(1, -1, -1), R = the optical axes, from MuJoCo's
    camera matrix `cam_xmat` (9 numbers, row-major; optical = MuJoCo's y and z flipped).
    Scalar Python, for the per-step controller; equal to the matrix form (tests)."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = cam_xmat
    c, s = math.cos(yaw), math.sin(yaw)
    # Rows of R_d: (c, s, 0), (s, -c, 0), (0, 0, -1); row b of R: (m_b0, -m_b1, -m_b2).
    e00, e01, e02 = c * m00 - s * m01, c * m10 - s * m11, c * m20 - s * m21
    e10, e11, e12 = s * m00 + c * m01, s * m10 + c * m11, s * m20 + c * m21
    e20, e21, e22 = m02, m12, m22
    return _rotvec_from(e00, e11, e22, e21 - e12, e02 - e20, e10 - e01)


def _rotvec(r: np.ndarray) -> np.ndarray:
    """Rotation vector [3] of rotation matrix `r` [3, 3] (axis * angle, angle < pi)."""
    r = np.asarray(r, dtype=float)
    return np.array(_rotvec_from(r[0, 0], r[1, 1], r[2, 2], r[2, 1] - r[1, 2],
                                 r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]))


def _as_slice(index: np.ndarray) -> slice | np.ndarray:
    i = np.asarray(index)
    if i.size and np.array_equal(i, np.arange(i[0], i[0] + i.size)):
        return slice(int(i[0]), int(i[0]) + i.size)
    return i


class PandaController:
    """Cartesian impedance on the Panda: same interface as `robot.ImpedanceController`
    (`command`, `setpoint_pos`, `setpoint_yaw`, `reset`, `apply`), plus `teleport`.

    `max_linear`, `max_angular`: speed caps (m/s, rad/s); `max_linear_accel`,
    `max_angular_accel`: how fast the equilibrium's velocity may change (m/s^2, rad/s^2)."""

    def __init__(self, model: mujoco.MjModel, max_linear: float, max_angular: float,
                 max_linear_accel: float, max_angular_accel: float,
                 guiding_axes: tuple[bool, ...] = (True,) * 6) -> None:
        self.model = model
        self._joints = [model.joint(j).id for j in ARM_JOINTS]
        self._qadr = np.array([model.jnt_qposadr[j] for j in self._joints])
        self._dadr = np.array([model.jnt_dofadr[j] for j in self._joints])
        self._motors = np.array([model.actuator(f"{j}_motor").id for j in ARM_JOINTS])
        self._cam = model.camera("wrist_cam").id
        self._cam_body = int(model.cam_bodyid[self._cam])
        self._cuff = model.body("panda/panda_link7").id
        self._range = model.jnt_range[self._joints].copy()
        self.limits = (max_linear, max_angular, max_linear_accel, max_angular_accel)
        self._sp = (0.0, 0.0, 0.0)  # the equilibrium's camera position (world, m)
        self.setpoint_yaw = 0.0
        self.command = np.zeros(4)
        # The equilibrium's world velocity (vx, vy, vz, yaw rate).
        self._velocity = (0.0, 0.0, 0.0, 0.0)
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self._unit = np.zeros((7, model.nv))
        self._unit[np.arange(7), self._dadr] = 1.0
        self._minv = np.zeros((7, model.nv))
        self.saturated = 0  # physics steps with a joint torque at its limit
        # Guiding mode: the hand (`HAND_STIFFNESS`) moves the free axes, the motors hold the
        # others (world axes at the camera, as Franka's setGuidingMode).
        self.teaching = False
        self._hand_gain = np.zeros((6, 20))  # the hand's wrench per entry of the state x
        self._held_gain = np.zeros((7, 20))
        self.set_guiding_axes(guiding_axes)
        self._gain = np.zeros((7, 20))
        self._x = np.zeros(20)
        self._tau = np.zeros(7)
        # Slices where the arm's joints and motors are contiguous (they are: the arm is the
        # model's first tree), index arrays otherwise.
        self._dofs = _as_slice(self._dadr)
        self._qpos = _as_slice(self._qadr)
        self._motor_slice = _as_slice(self._motors)
        self._since_refresh = 0

    @classmethod
    def for_sim(cls, model: mujoco.MjModel, guiding_axes: list[bool]) -> PandaController:
        """With the Franka driver's default caps and acceleration limits (held equal to
        drivers/franka/config.py by a test: the simulator may not import a driver), so a
        plan meets the same limits here as on the real arm."""
        max_linear, max_angular = driver_caps()
        return cls(model, max_linear=max_linear, max_angular=max_angular,
                   max_linear_accel=RELATIVE_DYNAMICS_FACTOR * PANDA_MAX_LINEAR_ACCEL,
                   max_angular_accel=RELATIVE_DYNAMICS_FACTOR * PANDA_MAX_ANGULAR_ACCEL,
                   guiding_axes=tuple(guiding_axes))

    @property
    def setpoint_pos(self) -> np.ndarray:
        """The equilibrium's camera position [3] (world, m)."""
        return np.array(self._sp)

    # --- poses ------------------------------------------------------------------------------
    def camera_pose(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Camera position [3] and R_world_ee [3, 3] (optical axes)."""
        r = data.cam_xmat[self._cam].reshape(3, 3) * np.array([1.0, -1.0, -1.0])[None, :]
        return data.cam_xpos[self._cam].copy(), r

    def yaw(self, data: mujoco.MjData) -> float:
        """The camera's yaw, unwrapped next to the equilibrium's (continuous across +-pi)."""
        _, r = self.camera_pose(data)
        measured = math.atan2(r[1, 0], r[0, 0])
        d = (measured - self.setpoint_yaw + math.pi) % (2 * math.pi) - math.pi
        return self.setpoint_yaw + d

    def _jacobian(self, data: mujoco.MjData) -> np.ndarray:
        """[6, 7] camera twist (world linear, world angular) per joint velocity."""
        mujoco.mj_jac(self.model, data, self._jacp, self._jacr, data.cam_xpos[self._cam],
                      self._cam_body)
        return np.vstack([self._jacp[:, self._dadr], self._jacr[:, self._dadr]])

    def teleport(self, data: mujoco.MjData, ee_pos: np.ndarray, yaw: float,
                 iterations: int = 300) -> None:
        """Put the arm at rest with the camera at `ee_pos`, yawed `yaw` (inverse kinematics
        from POSTURE: damped least squares, joint ranges kept); raises ValueError if the
        pose is out of reach."""
        target_r = robot.ee_rotation(yaw)
        q = POSTURE.copy()
        # Start with the shoulder turned towards the target (fewer iterations, no local
        # minimum with the arm reaching backwards).
        q[0] = math.atan2(ee_pos[1] - BASE_POS[1], ee_pos[0] - BASE_POS[0])
        lo, hi = self._range[:, 0], self._range[:, 1]
        err = np.inf
        for _ in range(iterations):
            data.qpos[self._qadr] = q
            mujoco.mj_kinematics(self.model, data)
            mujoco.mj_comPos(self.model, data)
            mujoco.mj_camlight(self.model, data)
            pos, r = self.camera_pose(data)
            e = np.concatenate([np.asarray(ee_pos) - pos, _rotvec(target_r @ r.T)])
            err = float(np.linalg.norm(e[:3]) + 0.1 * np.linalg.norm(e[3:]))
            if err < 1e-7:
                break
            j = self._jacobian(data)
            jjt = j @ j.T + 1e-4 * np.eye(6)
            dq = j.T @ np.linalg.solve(jjt, e)
            # Pull the redundancy towards the posture, inside J's nullspace.
            n = np.eye(7) - j.T @ np.linalg.solve(jjt, j)
            dq += n @ (0.1 * (POSTURE - q))
            q = np.clip(q + dq, lo + 1e-3, hi - 1e-3)
        if err > 1e-4:
            raise ValueError(f"camera pose {np.round(ee_pos, 3).tolist()} yaw {yaw:.2f} is out "
                             f"of the Panda's reach from {BASE_POS} (residual {err:.4f})")
        data.qpos[self._qadr] = q
        data.qvel[self._dadr] = 0.0

    def reset(self, ee_pos: np.ndarray, yaw: float) -> None:
        self._since_refresh = 0
        self._sp = tuple(float(v) for v in ee_pos)
        self.setpoint_yaw = float(yaw)
        self.command = np.zeros(4)
        self._velocity = (0.0, 0.0, 0.0, 0.0)

    # --- control ----------------------------------------------------------------------------
    def _equilibrium_velocity(self, dt: float) -> tuple[float, float, float, float]:
        """The command in world axes (vx, vy, vz, yaw rate), speed-capped, reached at the
        acceleration limits. Scalar Python: it runs every physics step."""
        vx, vy, vz, wz = self.command.tolist()
        c, s = math.cos(self.setpoint_yaw), math.sin(self.setpoint_yaw)
        tx, ty, tz, tw = c * vx + s * vy, s * vx - c * vy, -vz, -wz
        max_v, max_w, max_a, max_alpha = self.limits
        lin = math.sqrt(tx * tx + ty * ty + tz * tz)
        scale = min(1.0, max_v / lin if lin > 0 else 1.0, max_w / abs(tw) if tw else 1.0)
        # Uniform: the direction of motion is kept, as the driver does.
        tx, ty, tz, tw = tx * scale, ty * scale, tz * scale, tw * scale
        ux, uy, uz, uw = self._velocity
        dx, dy, dz, dw = tx - ux, ty - uy, tz - uz, tw - uw
        step = math.sqrt(dx * dx + dy * dy + dz * dz)
        if step > max_a * dt:
            k = max_a * dt / step
            dx, dy, dz = dx * k, dy * k, dz * k
        dw = max(-max_alpha * dt, min(max_alpha * dt, dw))
        self._velocity = (ux + dx, uy + dy, uz + dz, uw + dw)
        return self._velocity

    def limit_violation(self, data: mujoco.MjData) -> str | None:
        """What Franka's joint-position-limit reflex would say now, or None: the first arm
        joint within `LIMIT_MARGIN_RAD` of (or past) an end of its range."""
        q = data.qpos[self._qadr]
        lo, hi = self._range[:, 0], self._range[:, 1]
        at = np.flatnonzero((q < lo + LIMIT_MARGIN_RAD) | (q > hi - LIMIT_MARGIN_RAD))
        if at.size == 0:
            return None
        j = int(at[0])
        return (f"joint {j + 1} reached its position limit ({q[j]:.3f} rad; range "
                f"{lo[j]:.3f} to {hi[j]:.3f})")

    def set_guiding_axes(self, axes: tuple[bool, ...]) -> None:
        """Which axes (x, y, z, roll, pitch, yaw) guiding mode frees from now on."""
        if len(axes) != 6:
            raise ValueError(f"guiding axes need 6 flags (x, y, z, roll, pitch, yaw), got {axes!r}")
        self._free = np.array(axes, dtype=float)
        self._since_refresh = 0

    def set_teaching(self, data: mujoco.MjData, enabled: bool) -> None:
        """Guiding mode on or off. On: the motors go idle on the free axes (the arm's weight
        stays compensated; the held axes stay under impedance) and the equilibrium becomes
        where the hand means the camera to be; off: the hand lets go and the impedance
        holds the camera where it stands."""
        pos, _ = self.camera_pose(data)
        self._sp, self.setpoint_yaw = tuple(pos.tolist()), self.yaw(data)
        self._velocity = (0.0, 0.0, 0.0, 0.0)
        self.teaching = bool(enabled)
        self._since_refresh = 0
        data.ctrl[self._motor_slice] = 0.0
        data.xfrc_applied[self._cuff] = 0.0

    def _push(self, data: mujoco.MjData, wrench: np.ndarray) -> None:
        """The hand's wrench [6] (force, torque; world; about the camera) applied to the cuff:
        link 7, above the F/T sensor, so the sensor feels contact as when a person presses
        the arm onto something (MuJoCo applies `xfrc_applied` at the body's centre of
        mass, hence the moment of the force about it)."""
        b = self._cuff
        arm = data.cam_xpos[self._cam] - data.xipos[b]
        out = data.xfrc_applied[b]
        out[:3] = wrench[:3]
        out[3:] = wrench[3:] + np.cross(arm, wrench[:3])

    def _refresh_dynamics(self, data: mujoco.MjData) -> None:
        """The posture-dependent terms, kept for `DYNAMICS_EVERY` physics steps. With J the
        camera's Jacobian, D = 2 sqrt(K diag(Lambda)) and N^T the nullspace projector,
            tau = J^T (K e - D J qdot) + N^T (Kp (q_posture - q) - Kd qdot)
        is one matrix [7, 20] times [e (6), qdot (7), q_posture - q (7)]."""
        j = self._jacobian(data)
        # M^-1 on the arm's joints (the fingers hang below them: not the arm block's inverse).
        mujoco.mj_solveM(self.model, data, self._minv, self._unit)
        minv = self._minv[:, self._dadr]
        lam = np.linalg.inv(j @ minv @ j.T + 1e-6 * np.eye(6))  # damped near singularities
        damping = 2.0 * DAMPING_RATIO * np.sqrt(STIFFNESS * np.clip(np.diag(lam), 1e-6, None))
        # Dynamically consistent nullspace: posture torques that do not move the camera.
        null_t = np.eye(7) - j.T @ (minv @ j.T @ lam).T
        self._gain[:, 0:6] = j.T * STIFFNESS
        self._gain[:, 6:13] = -((j.T * damping) @ j + POSTURE_DAMPING * null_t)
        self._gain[:, 13:20] = POSTURE_STIFFNESS * null_t
        if self.teaching:
            free, held = self._free, 1.0 - self._free
            hand_damping = 2.0 * HAND_DAMPING_RATIO * np.sqrt(
                HAND_STIFFNESS * np.clip(np.diag(lam), 1e-6, None))
            self._hand_gain[:, 0:6] = np.diag(HAND_STIFFNESS * free)
            self._hand_gain[:, 6:13] = -(j * (hand_damping * free)[:, None])
            # The axes guiding mode does not free stay under the impedance controller.
            self._held_gain[:, 0:6] = j.T * (STIFFNESS * held)
            self._held_gain[:, 6:13] = -((j.T * (damping * held)) @ j)

    def apply(self, data: mujoco.MjData, dt: float) -> None:
        if self._since_refresh == 0:
            self._refresh_dynamics(data)
        self._since_refresh = (self._since_refresh + 1) % DYNAMICS_EVERY
        vx, vy, vz, vw = self._equilibrium_velocity(dt)
        px, py, pz = data.cam_xpos[self._cam].tolist()
        sx, sy, sz = self._sp
        sx, sy, sz = sx + vx * dt, sy + vy * dt, sz + vz * dt
        # Leash: the equilibrium stays within reach of where the camera actually is.
        lx, ly, lz = sx - px, sy - py, sz - pz
        dist = math.sqrt(lx * lx + ly * ly + lz * lz)
        if dist > LEASH_M:
            k = LEASH_M / dist
            sx, sy, sz = px + lx * k, py + ly * k, pz + lz * k
        xmat = data.cam_xmat[self._cam].tolist()
        m00, m10 = xmat[0], xmat[3]
        yaw_sp = self.setpoint_yaw + vw * dt
        measured = math.atan2(m10, m00)  # R_world_ee[1, 0], R_world_ee[0, 0]
        yaw_now = self.setpoint_yaw + (measured - self.setpoint_yaw + math.pi) % (2 * math.pi) \
            - math.pi
        yaw_sp = min(max(yaw_sp, yaw_now - LEASH_RAD), yaw_now + LEASH_RAD)
        self._sp, self.setpoint_yaw = (sx, sy, sz), yaw_sp

        x = self._x
        x[3:6] = orientation_error(yaw_sp, xmat)
        x[0], x[1], x[2] = sx - px, sy - py, sz - pz
        x[6:13] = data.qvel[self._dofs]
        np.subtract(POSTURE, data.qpos[self._qpos], out=x[13:20])
        if self.teaching:
            self._push(data, self._hand_gain @ x)
            np.clip(self._held_gain @ x, -TORQUE_LIMITS, TORQUE_LIMITS, out=self._tau)
            data.ctrl[self._motor_slice] = self._tau
            return
        tau = self._gain @ x
        np.clip(tau, -TORQUE_LIMITS, TORQUE_LIMITS, out=self._tau)
        if not np.array_equal(self._tau, tau):
            self.saturated += 1
        data.ctrl[self._motor_slice] = self._tau
