"""Ground truth for point tracking: 3D points fixed on bodies, projected into the wrist camera,
occluded where the depth buffer shows something nearer.

Points are named by body id + coordinates in that body's frame, so they are the same physical
points in every episode of a task (the world's body ids do not change between resets).
Pixel coordinates: (x, y), x right, y down, pixel (i, j) covers [j, j+1) x [i, i+1).
"""

from __future__ import annotations

import mujoco
import numpy as np

from robotap.sim.physics import CAMERA, Physics

# A point counts as visible if the depth buffer at its pixel is no nearer than this.
DEPTH_TOLERANCE_M = 0.004
DEPTH_TOLERANCE_REL = 0.02


def camera_pose(physics: Physics, data: mujoco.MjData | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """EE / optical frame in world: position [3], R_world_cam [3, 3] (x right, y down, z fwd)."""
    d = physics.data if data is None else data
    cam = physics.model.camera(CAMERA).id
    return d.cam_xpos[cam].copy(), d.cam_xmat[cam].reshape(3, 3) * np.array([1.0, -1.0, -1.0])


def body_points_world(physics: Physics, body_ids: np.ndarray, local: np.ndarray,
                      data: mujoco.MjData | None = None) -> np.ndarray:
    """[N, 3] world positions of points `local` [N, 3] (body frames) on bodies `body_ids` [N]."""
    d = physics.data if data is None else data
    ids = np.asarray(body_ids, dtype=int)
    rot = d.xmat[ids].reshape(-1, 3, 3)
    return d.xpos[ids] + np.einsum("nij,nj->ni", rot, np.asarray(local, dtype=float))


def project(physics: Physics, points: np.ndarray, width: int, height: int,
            data: mujoco.MjData | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World points [N, 3] -> pixels [N, 2] float (x, y) and depth along the optical axis [N] m
    (negative = behind the camera)."""
    pos, rot = camera_pose(physics, data)
    k = physics.intrinsics(width, height)
    p = (np.asarray(points, dtype=float) - pos) @ rot  # rows: rot.T @ (p - pos)
    z = p[:, 2]
    safe = np.where(np.abs(z) < 1e-9, 1e-9, z)
    xy = np.stack([k.fx * p[:, 0] / safe + k.cx, k.fy * p[:, 1] / safe + k.cy], axis=1)
    return xy, z


def visible(xy: np.ndarray, depth: np.ndarray, depth_buffer: np.ndarray) -> np.ndarray:
    """[N] bool: inside the image, in front of the camera, and not behind a nearer surface."""
    h, w = depth_buffer.shape
    col = np.floor(xy[:, 0]).astype(int)
    row = np.floor(xy[:, 1]).astype(int)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h) & (depth > 0)
    seen = np.zeros(len(xy), dtype=bool)
    buf = depth_buffer[row[inside], col[inside]]
    tol = DEPTH_TOLERANCE_M + DEPTH_TOLERANCE_REL * depth[inside]
    seen[inside] = buf > depth[inside] - tol
    return seen


def track(physics: Physics, body_ids: np.ndarray, local: np.ndarray, width: int, height: int,
          data: mujoco.MjData | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth tracks now: pixels [N, 2] (x, y) and visibility [N] bool."""
    world = body_points_world(physics, body_ids, local, data)
    xy, z = project(physics, world, width, height, data)
    depth = physics.render_depth(width, height, data=data)
    return xy, visible(xy, z, depth)


def unproject(physics: Physics, xy: np.ndarray, width: int, height: int,
              data: mujoco.MjData | None = None) -> tuple[np.ndarray, np.ndarray]:
    """What is seen at pixels `xy` [N, 2]: body ids [N] int32 and points in body frames [N, 3].

    Raises ValueError naming the pixel if it sees nothing (the sky) or lies outside."""
    xy = np.asarray(xy, dtype=float)
    depth = physics.render_depth(width, height, data=data)
    seg = physics.render_segmentation(width, height, data=data)
    col = np.floor(xy[:, 0]).astype(int)
    row = np.floor(xy[:, 1]).astype(int)
    bad = (col < 0) | (col >= width) | (row < 0) | (row >= height)
    if np.any(bad):
        raise ValueError(f"query pixels outside the {width}x{height} image: {xy[bad].tolist()}")
    ids = seg[row, col]
    if np.any(ids < 0):
        raise ValueError(f"query pixels see no geometry: {xy[ids < 0].tolist()}")
    d = depth[row, col].astype(float)
    k = physics.intrinsics(width, height)
    pos, rot = camera_pose(physics, data)
    cam = np.stack([(xy[:, 0] - k.cx) / k.fx * d, (xy[:, 1] - k.cy) / k.fy * d, d], axis=1)
    world = pos + cam @ rot.T
    dd = physics.data if data is None else data
    brot = dd.xmat[ids].reshape(-1, 3, 3)
    local = np.einsum("nji,nj->ni", brot, world - dd.xpos[ids])
    return ids.astype(np.int32), local
