"""A pinhole camera over a static 3D point cloud, moved by the controller's own commands: the
smallest plant that closes the servo loop, for controller tests and benchmarks (the MuJoCo
scenes of `robotap.sim` are the real one).

Frames: points are in the camera frame (x right, y down, z along the optical axis, metres).
Commands are in the servo's action frame (`robotap.algorithms.jacobian`): the negated camera
twist, `xi = -(v_cam, w_cam)`, 4-DoF (x, y, z, rz) or 6-DoF (x, y, z, rx, ry, rz).
"""

from __future__ import annotations

import numpy as np

__all__ = ["rotation_matrix", "camera_twist", "move_camera", "project_points"]


def rotation_matrix(rotvec: np.ndarray) -> np.ndarray:
    """[3, 3] rotation of the rotation vector `rotvec` ([3], radians; Rodrigues)."""
    w = np.asarray(rotvec, dtype=np.float64)
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(theta) * kx + (1.0 - np.cos(theta)) * (kx @ kx)


def camera_twist(action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(v_cam [3] m/s, w_cam [3] rad/s) in the camera frame for an action-frame command."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape == (4,):
        return -a[:3], np.array([0.0, 0.0, -a[3]])
    if a.shape == (6,):
        return -a[:3], -a[3:]
    raise ValueError(f"camera_twist: action must be [4] or [6], got shape {a.shape}")


def move_camera(points_cam: np.ndarray, action: np.ndarray, dt_s: float) -> np.ndarray:
    """The static scene's points in the camera frame after the camera moved with the constant
    command `action` for `dt_s` seconds. points_cam: [M, 3]. Returns [M, 3]."""
    v, w = camera_twist(action)
    rot = rotation_matrix(w * dt_s)
    # Camera pose update T <- T * exp(twist dt): a point X seen from the camera becomes
    # R^T (X - v dt) (first order in dt, exact for a pure translation or a pure rotation).
    return (np.asarray(points_cam) - v * dt_s) @ rot


def project_points(
    points_cam: np.ndarray,
    focal_px: float,
    image_size: tuple[int, int],
    near: float = 1e-3,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of the camera-frame points and whether each is visible.

    points_cam: [M, 3]. focal_px: focal length in pixels (principal point at the image centre).
    Returns (points [M, 2] float64 (x, y) px, visible [M] bool: in front of the camera and
    inside the image). Points behind the camera get NaN pixels.
    """
    pts = np.asarray(points_cam, dtype=np.float64)
    height, width = image_size
    z = pts[:, 2]
    in_front = z > near
    safe = np.where(in_front, z, 1.0)
    px = np.empty((pts.shape[0], 2))
    px[:, 0] = focal_px * pts[:, 0] / safe + width / 2.0
    px[:, 1] = focal_px * pts[:, 1] / safe + height / 2.0
    px[~in_front] = np.nan
    inside = (px[:, 0] >= 0) & (px[:, 0] < width) & (px[:, 1] >= 0) & (px[:, 1] < height)
    return px, in_front & inside
