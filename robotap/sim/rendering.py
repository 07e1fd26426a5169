"""Off-screen renders of one MuJoCo camera: colour, depth, body segmentation, with one
renderer (GL context) kept per image size. Shared by the task world (`physics.Physics`) and
the servo-ablation scene (`servo_bench.scene.ServoScene`)."""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from contextlib import contextmanager

import mujoco
import numpy as np

from robotap.sim import GL_INSTALL_HINT

_CORNERS = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).T.reshape(-1, 3)


def outside_frustum(centres: np.ndarray, rotations: np.ndarray, half_sizes: np.ndarray,
                    cam_pos: np.ndarray, cam_mat: np.ndarray, fovy_deg: float, aspect: float,
                    znear: float) -> np.ndarray:
    """Which boxes lie wholly outside a MuJoCo camera's view: all 8 corners beyond one of
    its planes (near, left, right, top, bottom). Conservative: a box that only straddles a
    corner of the view is kept.

    centres: [N, 3] world; rotations: [N, 3, 3] box-to-world; half_sizes: [N, 3]; cam_pos:
    [3]; cam_mat: [3, 3] camera-to-world (MuJoCo's camera axes: x right, y up, looking along
    -z); aspect: width / height. Returns [N] bool.
    """
    corners = (np.asarray(centres)[:, None, :]
               + np.einsum("nij,nkj->nki", rotations, _CORNERS[None] * half_sizes[:, None, :]))
    p = (corners - cam_pos) @ np.asarray(cam_mat)  # [N, 8, 3] camera coordinates
    tan_v = math.tan(math.radians(fovy_deg) / 2)
    tan_h = tan_v * aspect
    depth = -p[..., 2]
    out = np.all(depth < znear, axis=1)
    for k, tan in ((0, tan_h), (1, tan_v)):
        out |= np.all(p[..., k] > tan * depth, axis=1)
        out |= np.all(-p[..., k] > tan * depth, axis=1)
    return out


class CameraRenders:
    """`cull`: geoms to leave out of a render while their bounding box is wholly outside
    the camera's view (an arm's high-polygon link meshes, mostly behind the wrist camera):
    the image is the same, the render cheaper."""

    def __init__(self, model: mujoco.MjModel, camera: str, cull: np.ndarray | None = None
                 ) -> None:
        self.model = model
        self.camera = camera
        self._cam = model.camera(camera).id
        self._cull = np.asarray([] if cull is None else cull, dtype=np.int64)
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}

    @contextmanager
    def _culled(self, data: mujoco.MjData, width: int, height: int) -> Iterator[None]:
        """Geoms out of view get alpha 0 while the scene is built (MuJoCo skips them)."""
        if self._cull.size == 0:
            yield
            return
        m, g = self.model, self._cull
        aabb = m.geom_aabb[g]  # [centre offset, half sizes] in each geom's frame
        rot = data.geom_xmat[g].reshape(-1, 3, 3)
        centres = data.geom_xpos[g] + np.einsum("nij,nj->ni", rot, aabb[:, :3])
        out = g[outside_frustum(
            centres, rot, aabb[:, 3:], data.cam_xpos[self._cam],
            data.cam_xmat[self._cam].reshape(3, 3), float(m.cam_fovy[self._cam]),
            width / height, float(m.vis.map.znear * m.stat.extent))]
        alpha = m.geom_rgba[out, 3].copy()
        m.geom_rgba[out, 3] = 0.0
        try:
            yield
        finally:
            m.geom_rgba[out, 3] = alpha

    def _renderer(self, width: int, height: int) -> mujoco.Renderer:
        key = (width, height)
        if key not in self._renderers:
            try:
                self._renderers[key] = mujoco.Renderer(self.model, height=height, width=width)
            except Exception as e:  # MuJoCo raises FatalError or a GL library error
                raise RuntimeError(
                    f"cannot render the sim camera with MUJOCO_GL={os.environ.get('MUJOCO_GL')}"
                    f" ({e}); {GL_INSTALL_HINT}") from e
        return self._renderers[key]

    def rgb(self, data: mujoco.MjData, width: int, height: int) -> np.ndarray:
        """[H, W, 3] uint8."""
        r = self._renderer(width, height)
        with self._culled(data, width, height):
            r.update_scene(data, camera=self.camera)
        return r.render()

    def depth(self, data: mujoco.MjData, width: int, height: int) -> np.ndarray:
        """[H, W] float32, metres along the optical axis."""
        r = self._renderer(width, height)
        r.enable_depth_rendering()
        try:
            with self._culled(data, width, height):
                r.update_scene(data, camera=self.camera)
            return r.render().copy()
        finally:
            r.disable_depth_rendering()

    def segmentation(self, data: mujoco.MjData, width: int, height: int) -> np.ndarray:
        """Body id seen at each pixel [H, W] int32 (-1 where nothing is seen)."""
        r = self._renderer(width, height)
        r.enable_segmentation_rendering()
        try:
            with self._culled(data, width, height):
                r.update_scene(data, camera=self.camera)
            seg = r.render()
        finally:
            r.disable_segmentation_rendering()
        geom, kind = seg[..., 0], seg[..., 1]
        body = np.full(geom.shape, -1, np.int32)
        is_geom = (kind == int(mujoco.mjtObj.mjOBJ_GEOM)) & (geom >= 0)
        body[is_geom] = self.model.geom_bodyid[geom[is_geom]]
        return body

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
