"""Arm-side frame maths: the protocol's end-effector (EE) frame is the wrist camera's optical
frame (x right, y down, z forward); arms think in their flange or tool frame. Pure functions,
shared by the Franka and UR backends.

Names: T_a_b is the pose of frame b in frame a (4x4), R_a_b its rotation; a twist [6] is
(v, w): the linear velocity of a point (the named frame's origin) and the angular velocity.

- `Extrinsics`: the camera's pose w.r.t. the flange (the config's fixed mount).
- `expand_twist`: a 4-DoF [vx, vy, vz, wz] or 6-DoF command -> [6].
- `limit_twist`: scale a twist uniformly (direction kept) under linear/angular speed caps.
- `camera_twist_to_base` / `base_twist_to_camera`: camera-frame twist at the camera origin
  <-> twist of the tool point in base-parallel axes (libfranka's O_dP_EE, UR's speedL).
"""

from __future__ import annotations

from typing import Annotated

import msgspec
import numpy as np

Vec3 = Annotated[list[float], msgspec.Meta(min_length=3, max_length=3)]
Vec4 = Annotated[list[float], msgspec.Meta(min_length=4, max_length=4)]


def quat_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> rotation [3, 3]."""
    w, x, y, z = np.asarray(q_wxyz, dtype=float) / np.linalg.norm(q_wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation [3, 3] -> unit quaternion (w, x, y, z) with w >= 0."""
    r = np.asarray(r, dtype=float)
    trace = np.trace(r)
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = translation
    return t


def invert(t: np.ndarray) -> np.ndarray:
    r, p = t[:3, :3], t[:3, 3]
    return transform(r.T, -r.T @ p)


class Extrinsics(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """Pose of the camera's optical frame in the flange frame (T_flange_camera): where the
    mount puts the lens centre (m) and how the camera is turned (unit quaternion w, x, y, z).
    Measure from the adapter's CAD; the paper's servo needs it only roughly (it is
    uncalibrated), but a wrong rotation turns image-right into some other direction."""

    translation: Vec3 = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0])
    quaternion_wxyz: Vec4 = msgspec.field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0])

    def __post_init__(self) -> None:
        n = float(np.linalg.norm(self.quaternion_wxyz))
        if not abs(n - 1.0) < 1e-3:
            raise ValueError(f"quaternion_wxyz {self.quaternion_wxyz} is not a unit "
                             f"quaternion (norm {n:.4f})")

    def matrix(self) -> np.ndarray:
        """T_flange_camera [4, 4]."""
        return transform(quat_to_matrix(np.array(self.quaternion_wxyz)),
                         np.array(self.translation, dtype=float))


def expand_twist(velocity: np.ndarray, dof: int) -> np.ndarray:
    """[vx, vy, vz, wz] (dof 4) or [vx, vy, vz, wx, wy, wz] (dof 6) -> [6]; ValueError on a
    wrong shape, a non-finite entry, or a 6-vector with wx, wy != 0 on a 4-DoF arm."""
    v = np.asarray(velocity, dtype=float).reshape(-1)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"velocity command has non-finite entries: {v.tolist()}")
    if v.shape == (4,):
        return np.array([v[0], v[1], v[2], 0.0, 0.0, v[3]])
    if v.shape == (6,):
        if dof == 4 and (abs(v[3]) > 1e-12 or abs(v[4]) > 1e-12):
            raise ValueError(f"4-DoF arm (x, y, z, rz): wx, wy must be 0, got {v[3:5].tolist()}")
        return v.copy()
    raise ValueError(f"velocity command must have 4 or 6 entries, got shape {v.shape}")


def limit_twist(twist: np.ndarray, max_linear: float, max_angular: float
                ) -> tuple[np.ndarray, float]:
    """Scale `twist` [6] by one factor s <= 1 so |v| <= max_linear and |w| <= max_angular.
    Returns (limited twist, s). Uniform scaling keeps the direction of motion: a clipped
    servo command still points at the goal."""
    lin = float(np.linalg.norm(twist[:3]))
    ang = float(np.linalg.norm(twist[3:]))
    s = 1.0
    if lin > max_linear:
        s = min(s, max_linear / lin)
    if ang > max_angular:
        s = min(s, max_angular / ang)
    return twist * s, s


def camera_twist_to_base(twist_cam: np.ndarray, r_base_tool: np.ndarray,
                         t_tool_cam: np.ndarray) -> np.ndarray:
    """Camera twist [6] (camera axes, at the camera origin) -> twist of the tool point in
    base-parallel axes. `r_base_tool`: [3, 3] current tool orientation; `t_tool_cam`: [4, 4]
    camera pose in the tool frame. The rigid body's angular velocity is shared; the tool
    point moves with v_tool = v_cam + w x (p_tool - p_cam)."""
    r_base_cam = r_base_tool @ t_tool_cam[:3, :3]
    w = r_base_cam @ twist_cam[3:]
    lever = -(r_base_tool @ t_tool_cam[:3, 3])  # p_tool - p_cam, base axes
    v = r_base_cam @ twist_cam[:3] + np.cross(w, lever)
    return np.concatenate([v, w])


def base_twist_to_camera(twist_tool_base: np.ndarray, r_base_tool: np.ndarray,
                         t_tool_cam: np.ndarray) -> np.ndarray:
    """Inverse of `camera_twist_to_base`: measured tool twist -> camera twist (camera axes)."""
    r_base_cam = r_base_tool @ t_tool_cam[:3, :3]
    w = twist_tool_base[3:]
    lever = r_base_tool @ t_tool_cam[:3, 3]  # p_cam - p_tool, base axes
    v = twist_tool_base[:3] + np.cross(w, lever)
    return np.concatenate([r_base_cam.T @ v, r_base_cam.T @ w])
