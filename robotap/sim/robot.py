"""The simulated robot, built from MuJoCo primitives: a 4-DoF wrist (x, y, z, yaw) with a
Cartesian impedance-like controller, a parallel-jaw gripper, a wrist force-torque sensor and
a wrist camera that sees the fingertips.

Frames (all right-handed):
- world: z up, the table top at z = 0.
- wrist (flange) frame: origin at the flange, axes = world axes rotated by the yaw joint.
- end-effector (EE) frame = the camera's optical frame (OpenCV convention): origin at the camera
  centre, x right in the image, y down in the image, z along the optical axis (pointing down at
  the table). R_world_ee = Rz(yaw) @ diag(1, -1, -1). Velocity commands and the force-torque
  sensor use these axes, so the servo's 4-DoF command [vx, vy, vz, wz] maps one to one.
- tool centre point (TCP): between the fingertips; fixed in the EE frame at `TCP_IN_EE`.

Like the paper's Franka setpoint, a velocity command moves a *setpoint* that the wrist follows
through springs and dampers (stiffness `KP_*`, damping on the velocity error), so the wrist
lags the command by some tens of ms and presses with kp * penetration when blocked.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

# Geometry in the wrist frame (m).
CAMERA_IN_WRIST = np.array([0.0, 0.055, 0.0])
PALM_HALF = (0.055, 0.025, 0.02)
PALM_Z = -0.035
FINGER_TOP_Z = -0.055
FINGER_HALF = (0.008, 0.012, 0.04)
FINGERTIP_Z = FINGER_TOP_Z - 2 * FINGER_HALF[2]  # lowest point of the fingers: -0.135
TCP_IN_WRIST = np.array([0.0, 0.0, FINGERTIP_Z + 0.015])
MAX_WIDTH = 0.085  # Robotiq 2F-85 stroke
FINGER_SPEED = 0.15  # m/s of width change, like the 2F-85 at full speed

# R_wrist_ee = diag(1, -1, -1): fixed rotation from wrist axes to camera optical axes.
_FLIP = np.array([1.0, -1.0, -1.0])
TCP_IN_EE = (TCP_IN_WRIST - CAMERA_IN_WRIST) * _FLIP  # (0, 0.055, 0.12)

# Impedance (per joint): translational N/m, rotational N m/rad. Damping acts on the error
# between setpoint velocity and joint velocity (critically damped for the moving masses).
KP_XY = 1500.0
KP_Z = 1000.0
KP_YAW = 10.0
FORCE_LIMIT = 60.0
TORQUE_LIMIT = 5.0
GRIP_FORCE = 50.0  # on the tendon = 25 N per finger
# The setpoint may lead the wrist by at most this much (a Franka-like safety leash), so a
# blocked wrist presses with at most KP * leash instead of winding up.
LEASH_M = 0.03
LEASH_RAD = 0.3

ARM_JOINTS = ("arm_x", "arm_y", "arm_z", "arm_yaw")
WORKSPACE_LOW = (-0.5, -0.5, 0.05, -math.pi * 2)
WORKSPACE_HIGH = (0.5, 0.5, 0.8, math.pi * 2)

_MASSES = {"wrist": 0.3, "gripper": 0.5, "finger": 0.05, "camera": 0.05, "link": 0.05}


def add_robot(spec: mujoco.MjSpec, finger_material: str, body_material: str,
              camera_fovy_deg: float = 58.0) -> None:
    """Add the wrist chain, gripper, sensor and camera to `spec` (camera named `wrist_cam`,
    vertical field of view `camera_fovy_deg`)."""
    parent = spec.worldbody
    axes = {"arm_x": (1, 0, 0), "arm_y": (0, 1, 0), "arm_z": (0, 0, 1)}
    for i, (name, axis) in enumerate(axes.items()):
        link = parent.add_body(name=f"{name}_link", mass=_MASSES["link"],
                               inertia=[1e-4, 1e-4, 1e-4], gravcomp=1.0)
        lo, hi = WORKSPACE_LOW[i], WORKSPACE_HIGH[i]
        link.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis,
                       range=[lo - 0.05, hi + 0.05], limited=mujoco.mjtLimited.mjLIMITED_TRUE)
        parent = link
    wrist = parent.add_body(name="wrist", mass=_MASSES["wrist"], inertia=[1e-3, 1e-3, 1e-3],
                            gravcomp=1.0)
    wrist.add_joint(name="arm_yaw", type=mujoco.mjtJoint.mjJNT_HINGE, axis=(0, 0, 1),
                    armature=0.005)
    wrist.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.035, 0.01, 0], pos=[0, 0, 0.01],
                   material=body_material, contype=0, conaffinity=0)

    add_gripper(spec, wrist, finger_material, body_material, camera_fovy_deg)

    # Impedance: a position spring (kp) plus a damper on the velocity error, per joint.
    gains = {"arm_x": (KP_XY, FORCE_LIMIT), "arm_y": (KP_XY, FORCE_LIMIT),
             "arm_z": (KP_Z, FORCE_LIMIT), "arm_yaw": (KP_YAW, TORQUE_LIMIT)}
    moving = {"arm_x": 1.1, "arm_y": 1.05, "arm_z": 1.0, "arm_yaw": 0.0065}
    for joint, (kp, limit) in gains.items():
        kv = 2.0 * math.sqrt(kp * moving[joint])
        a = spec.add_actuator(name=f"{joint}_spring", target=joint,
                              trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_position(kp=kp)
        a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.forcerange = [-limit, limit]
        a.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
        d = spec.add_actuator(name=f"{joint}_damper", target=joint,
                              trntype=mujoco.mjtTrn.mjTRN_JOINT)
        d.set_to_velocity(kv=kv)
        d.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
        d.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        d.forcerange = [-limit, limit]
    add_gripper_drive(spec)


def add_gripper(spec: mujoco.MjSpec, parent: mujoco.MjsBody, finger_material: str,
                body_material: str, camera_fovy_deg: float,
                pos: tuple[float, float, float] = (0.0, 0.0, 0.0),
                quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)) -> None:
    """The flange's payload under `parent` (its frame at `pos`, `quat` in the parent's, z away
    from the fingers): the F/T sensor site, the 2F-85-like gripper with its actuator, the
    camera (`wrist_cam`) and the TCP site; `add_gripper_drive` adds its actuator and sensor
    readings. Every robot carries the same one, so the camera sees the fingertips from the
    same place whatever arm holds it."""
    box = mujoco.mjtGeom.mjGEOM_BOX
    # The gripper hangs rigidly under the flange; the sensor site measures what flows between.
    gripper = parent.add_body(name="gripper", gravcomp=1.0, pos=list(pos), quat=list(quat))
    gripper.add_site(name="ft_site", quat=[0, 1, 0, 0], size=[0.005, 0, 0], group=4)
    gripper.add_geom(name="palm", type=box, size=list(PALM_HALF), pos=[0, 0, PALM_Z],
                     mass=_MASSES["gripper"], material=body_material)
    gripper.add_geom(name="camera_housing", type=box, size=[0.015, 0.015, 0.012],
                     pos=[CAMERA_IN_WRIST[0], CAMERA_IN_WRIST[1], CAMERA_IN_WRIST[2] + 0.015],
                     mass=_MASSES["camera"], material=body_material)
    gripper.add_camera(name="wrist_cam", pos=CAMERA_IN_WRIST.tolist(), quat=[1, 0, 0, 0],
                       fovy=camera_fovy_deg)
    gripper.add_site(name="tcp", pos=TCP_IN_WRIST.tolist(), size=[0.004, 0, 0], group=4)

    for side, sign in (("left", -1.0), ("right", 1.0)):
        finger = gripper.add_body(name=f"finger_{side}", pos=[0, 0, FINGER_TOP_Z], gravcomp=1.0)
        finger.add_joint(name=f"finger_{side}", type=mujoco.mjtJoint.mjJNT_SLIDE,
                         axis=(sign, 0, 0), range=[0, MAX_WIDTH / 2],
                         limited=mujoco.mjtLimited.mjLIMITED_TRUE, damping=5.0, armature=0.01)
        # Inner face at x = sign * q (q = half opening) once the joint moves it.
        finger.add_geom(name=f"finger_{side}", type=box, size=list(FINGER_HALF),
                        pos=[sign * FINGER_HALF[0], 0, -FINGER_HALF[2]], mass=_MASSES["finger"],
                        material=finger_material, friction=[1.5, 0.02, 0.002], condim=4,
                        solref=[0.01, 1], solimp=[0.95, 0.99, 0.001, 0.5, 2])
    # The 2F-85's linkage keeps the jaws symmetric: a stiff joint equality, and the actuator
    # pulls on a tendon through both fingers so neither lags.
    eq = spec.add_equality(type=mujoco.mjtEq.mjEQ_JOINT, name1="finger_left",
                           name2="finger_right", data=[0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0])
    eq.solref = [0.004, 1]
    tendon = spec.add_tendon(name="grip")
    tendon.wrap_joint("finger_left", 0.5)
    tendon.wrap_joint("finger_right", 0.5)


def add_gripper_drive(spec: mujoco.MjSpec) -> None:
    """The gripper's actuator and the F/T sensor readings (after the arm's actuators, so the
    gantry's model is the one its demos were recorded with)."""
    g = spec.add_actuator(name="gripper", target="grip", trntype=mujoco.mjtTrn.mjTRN_TENDON)
    g.set_to_position(kp=2000.0, kv=40.0)
    g.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    g.forcerange = [-GRIP_FORCE, GRIP_FORCE]
    g.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE

    spec.add_sensor(name="ft_force", type=mujoco.mjtSensor.mjSENS_FORCE,
                    objtype=mujoco.mjtObj.mjOBJ_SITE, objname="ft_site")
    spec.add_sensor(name="ft_torque", type=mujoco.mjtSensor.mjSENS_TORQUE,
                    objtype=mujoco.mjtObj.mjOBJ_SITE, objname="ft_site")


def rot_z(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def ee_rotation(yaw: float) -> np.ndarray:
    """R_world_ee for wrist yaw `yaw` (rad)."""
    return rot_z(yaw) * _FLIP[None, :]


def wrist_from_ee(ee_pos: np.ndarray, yaw: float) -> np.ndarray:
    """Flange position for a camera (EE) position and yaw."""
    return np.asarray(ee_pos) - rot_z(yaw) @ CAMERA_IN_WRIST


class ImpedanceController:
    """Integrates an EE-frame velocity command into a setpoint and drives the joint springs.

    State: setpoint EE position (world, m) and yaw (rad); the held command [vx, vy, vz, wz] in
    the EE frame. `apply(data, dt)` is called once per physics step.
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        self._qadr = [int(model.jnt_qposadr[model.joint(j).id]) for j in ARM_JOINTS]
        self._dadr = [int(model.jnt_dofadr[model.joint(j).id]) for j in ARM_JOINTS]
        # The gantry has no guiding mode: a teaching hand moves its setpoint (set_teaching).
        self.teaching = False
        self._spring = [model.actuator(f"{j}_spring").id for j in ARM_JOINTS]
        self._damper = [model.actuator(f"{j}_damper").id for j in ARM_JOINTS]
        self.setpoint_pos = np.zeros(3)
        self.setpoint_yaw = 0.0
        self.command = np.zeros(4)

    def teleport(self, data: mujoco.MjData, ee_pos: np.ndarray, yaw: float) -> None:
        """Put the wrist at rest with the camera at `ee_pos`, yawed `yaw`."""
        wrist = wrist_from_ee(ee_pos, yaw)
        data.qpos[self._qadr] = (*wrist, yaw)
        data.qvel[self._dadr] = 0.0

    def yaw(self, data: mujoco.MjData) -> float:
        """The camera's yaw (the yaw joint: continuous)."""
        return float(data.qpos[self._qadr[3]])

    def set_teaching(self, data: mujoco.MjData, enabled: bool) -> None:
        """No guiding mode: a hand's motion is the setpoint's, as a command is."""
        return None

    def limit_violation(self, data: mujoco.MjData) -> str | None:
        """No joint-limit reflex: the gantry's slides span the workspace."""
        return None

    def reset(self, ee_pos: np.ndarray, yaw: float) -> None:
        self.setpoint_pos = np.asarray(ee_pos, dtype=float).copy()
        self.setpoint_yaw = float(yaw)
        self.command = np.zeros(4)

    def joint_targets(self) -> np.ndarray:
        wrist = wrist_from_ee(self.setpoint_pos, self.setpoint_yaw)
        return np.array([wrist[0], wrist[1], wrist[2], self.setpoint_yaw])

    def apply(self, data: mujoco.MjData, dt: float) -> None:
        # Scalar Python on purpose: this runs every physics step, and small numpy calls would
        # cost more than the physics step itself.
        vx, vy, vz, wz = (float(v) for v in self.command)
        yaw = self.setpoint_yaw
        c, s = math.cos(yaw), math.sin(yaw)
        # EE axes in world: x = (c, s, 0), y = -(-s, c, 0), z = (0, 0, -1).
        wx_, wy_, wz_ = c * vx + s * vy, s * vx - c * vy, -vz
        yaw_rate = -wz
        px = self.setpoint_pos[0] + wx_ * dt
        py = self.setpoint_pos[1] + wy_ * dt
        pz = self.setpoint_pos[2] + wz_ * dt
        yaw = yaw + yaw_rate * dt
        c, s = math.cos(yaw), math.sin(yaw)
        cx, cy, cz = CAMERA_IN_WRIST
        target = [px - (c * cx - s * cy), py - (s * cx + c * cy), pz - cz, yaw]
        qpos = data.qpos
        leashed = False
        for i, lim in enumerate((LEASH_M, LEASH_M, LEASH_M, LEASH_RAD)):
            q = float(qpos[self._qadr[i]])
            # Leash: keep the setpoint within reach of where the wrist actually is.
            if target[i] - q > lim:
                target[i], leashed = q + lim, True
            elif target[i] - q < -lim:
                target[i], leashed = q - lim, True
            target[i] = min(max(target[i], WORKSPACE_LOW[i]), WORKSPACE_HIGH[i])
        if leashed:
            yaw = target[3]
            c, s = math.cos(yaw), math.sin(yaw)
            px, py, pz = target[0] + c * cx - s * cy, target[1] + s * cx + c * cy, target[2] + cz
        self.setpoint_pos = np.array([px, py, pz])
        self.setpoint_yaw = yaw
        # d/dt of (p - Rz(yaw) c): the flange swings around the camera when yawing.
        rates = (wx_ + yaw_rate * (s * cx + c * cy), wy_ - yaw_rate * (c * cx - s * cy), wz_,
                 yaw_rate)
        ctrl = data.ctrl
        for i in range(4):
            ctrl[self._spring[i]] = target[i]
            ctrl[self._damper[i]] = rates[i]
