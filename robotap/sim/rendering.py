"""Off-screen renders of one MuJoCo camera: colour, depth, body segmentation, with one
renderer (GL context) kept per image size. Shared by the task world (`physics.Physics`) and
the servo-ablation scene (`servo_bench.scene.ServoScene`)."""

from __future__ import annotations

import os

import mujoco
import numpy as np

from robotap.sim import GL_INSTALL_HINT


class CameraRenders:
    def __init__(self, model: mujoco.MjModel, camera: str) -> None:
        self.model = model
        self.camera = camera
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}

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
        r.update_scene(data, camera=self.camera)
        return r.render()

    def depth(self, data: mujoco.MjData, width: int, height: int) -> np.ndarray:
        """[H, W] float32, metres along the optical axis."""
        r = self._renderer(width, height)
        r.enable_depth_rendering()
        try:
            r.update_scene(data, camera=self.camera)
            return r.render().copy()
        finally:
            r.disable_depth_rendering()

    def segmentation(self, data: mujoco.MjData, width: int, height: int) -> np.ndarray:
        """Body id seen at each pixel [H, W] int32 (-1 where nothing is seen)."""
        r = self._renderer(width, height)
        r.enable_segmentation_rendering()
        try:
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
