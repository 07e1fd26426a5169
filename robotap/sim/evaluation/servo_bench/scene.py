"""The servo-benchmark world: a free-flying camera over one textured object on a textured
background plane (paper, appendix "Simulated ablations").

One MjModel holds every object of the dataset (all at the world origin) and a pool of
background planes (all at z = 0); `show(object, background)` makes exactly one of each visible
(the others get alpha 0, which MuJoCo leaves out of the colour, depth and segmentation
renders). One model per process means one OpenGL context per process, however many
trajectories it runs.

The camera is a body with a free joint, moved kinematically: its pose is the whole of `qpos`
(7 numbers), nothing is ever stepped. The camera is named `wrist_cam` and `ServoScene` offers
the part of `robotap.sim.physics.Physics` that `robotap.sim.ground_truth` and the `oracle`
tracker use (`model`, `data`, `intrinsics`, `render_depth`, `render_segmentation`,
`scratch_data`), so both work on this scene unchanged.

Poses: `CameraPose(position [3] m, rotation [3, 3])`, rotation = R_world_cam of the optical
frame (x right, y down, z along the optical axis), as `ground_truth.camera_pose` returns it.
"""

from __future__ import annotations

import os
from typing import NamedTuple

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from robotap.sim.evaluation.servo_bench import assets  # noqa: E402
from robotap.sim.ground_truth import CAMERA  # noqa: E402
from robotap.sim.physics import Intrinsics  # noqa: E402
from robotap.sim.rendering import CameraRenders  # noqa: E402

__all__ = ["CameraPose", "ServoScene", "CAMERA_FOVY_DEG", "BACKGROUND_TILE_M"]

CAMERA_FOVY_DEG = 70.0  # a wrist camera's field of view; the controller assumes 90 (jacobian.py)
BACKGROUND_TILE_M = 0.6  # one background texture repeat spans this many metres
_BACKGROUND_HALF_M = 2.4
_OPTICAL_FROM_MJ = np.array([1.0, -1.0, -1.0])  # MuJoCo cameras look along -z with y up
_GEOM_TYPES = {
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
}


class CameraPose(NamedTuple):
    """position: [3] m, world. rotation: [3, 3] R_world_cam, optical frame (x right, y down,
    z forward)."""

    position: np.ndarray
    rotation: np.ndarray


def _add_texture(spec: mujoco.MjSpec, name: str, image: np.ndarray, cube: bool,
                 texrepeat: tuple[float, float] = (1.0, 1.0)) -> None:
    image = np.ascontiguousarray(image, dtype=np.uint8)
    tex = spec.add_texture(
        name=name,
        type=mujoco.mjtTexture.mjTEXTURE_CUBE if cube else mujoco.mjtTexture.mjTEXTURE_2D,
        width=image.shape[1], height=image.shape[0], nchannel=3,
    )
    tex.data = image.tobytes()
    mat = spec.add_material(name=name, specular=0.15, shininess=0.3)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = name
    mat.texrepeat = list(texrepeat)
    mat.texuniform = not cube


class ServoScene:
    """The benchmark world (see the module docstring). Deterministic in `seed`.

    num_objects: objects in the model (the dataset uses 20). num_backgrounds: size of the
    background pool each trajectory draws its three backgrounds from.
    """

    def __init__(self, seed: int = 0, num_objects: int = 20, num_backgrounds: int = 16) -> None:
        if num_objects < 1 or num_backgrounds < 3:
            raise ValueError(f"ServoScene needs >= 1 object and >= 3 backgrounds, got "
                             f"{num_objects} and {num_backgrounds}")
        self.seed = seed
        self.designs = [assets.design_object(seed * 1000 + i) for i in range(num_objects)]
        spec = mujoco.MjSpec()
        spec.modelname = f"servo_bench_{seed}"
        spec.option.gravity = [0.0, 0.0, 0.0]
        vis = spec.visual
        vis.global_.offwidth = 640
        vis.global_.offheight = 480
        vis.quality.shadowsize = 0  # shadows and MSAA cost ~20x per frame on a software renderer
        vis.quality.offsamples = 0
        vis.headlight.ambient = [0.4, 0.4, 0.4]
        vis.headlight.diffuse = [0.45, 0.45, 0.45]
        vis.headlight.specular = [0.05, 0.05, 0.05]
        spec.stat.extent = 1.0
        vis.map.znear = 0.005
        vis.map.zfar = 20.0
        world = spec.worldbody
        world.add_light(name="sun", pos=[0.4, -0.3, 2.0], dir=[-0.2, 0.15, -1.0],
                        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, castshadow=False,
                        diffuse=[0.45, 0.45, 0.45], specular=[0.1, 0.1, 0.1])
        repeat = 2.0 / BACKGROUND_TILE_M  # texuniform: repeats per 2 m (MuJoCo's convention)
        for k in range(num_backgrounds):
            name = f"background_{k}"
            _add_texture(spec, name, assets.background_texture(seed * 1000 + k), cube=False,
                         texrepeat=(repeat, repeat))
            world.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_PLANE,
                           size=[_BACKGROUND_HALF_M, _BACKGROUND_HALF_M, 0.1], material=name)
        for i, design in enumerate(self.designs):
            body = world.add_body(name=f"object_{i}")
            for j, part in enumerate(design.parts):
                name = f"object_{i}_part_{j}"
                _add_texture(spec, name, assets.face_textures(part.texture_seed, part.rgb),
                             cube=True)
                body.add_geom(name=name, type=_GEOM_TYPES[part.shape], size=list(part.size),
                              pos=list(part.pos), quat=list(part.quat), material=name)
        cam_body = world.add_body(name="camera", mass=0.1, inertia=[1e-4, 1e-4, 1e-4])
        cam_body.add_freejoint(name="camera")
        cam_body.add_camera(name=CAMERA, fovy=CAMERA_FOVY_DEG)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._background_geoms = np.array([m.geom(f"background_{k}").id
                                           for k in range(num_backgrounds)])
        self.object_body_ids = np.array([m.body(f"object_{i}").id for i in range(num_objects)])
        self._object_geoms = [np.flatnonzero(m.geom_bodyid == b) for b in self.object_body_ids]
        self._cam = m.camera(CAMERA).id
        self._renders = CameraRenders(m, CAMERA)
        self._shown: tuple[int, int] = (-1, -1)
        self.show(0, 0)
        self.set_camera_pose(CameraPose(np.array([0.0, 0.0, 0.3]),
                                        np.diag([1.0, -1.0, -1.0])))

    @property
    def num_objects(self) -> int:
        return len(self.designs)

    @property
    def num_backgrounds(self) -> int:
        return len(self._background_geoms)

    # --- what is visible --------------------------------------------------------------------
    def show(self, object_index: int, background_index: int) -> None:
        """Make object `object_index` and background `background_index` the visible ones."""
        if not 0 <= object_index < self.num_objects:
            raise ValueError(f"object index {object_index} outside [0, {self.num_objects})")
        if not 0 <= background_index < self.num_backgrounds:
            raise ValueError(
                f"background index {background_index} outside [0, {self.num_backgrounds})")
        alpha = self.model.geom_rgba[:, 3]
        alpha[self._background_geoms] = 0.0
        alpha[self._background_geoms[background_index]] = 1.0
        for i, geoms in enumerate(self._object_geoms):
            alpha[geoms] = 1.0 if i == object_index else 0.0
        self._shown = (object_index, background_index)

    @property
    def shown(self) -> tuple[int, int]:
        """(object index, background index) currently visible."""
        return self._shown

    def object_centre(self, object_index: int) -> np.ndarray:
        """[3] world position the benchmark's camera poses are defined about."""
        return np.array(self.designs[object_index].centre)

    # --- the camera -------------------------------------------------------------------------
    def qpos_of(self, pose: CameraPose) -> np.ndarray:
        """[7] qpos (the camera's free joint) that puts the camera at `pose`."""
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, (np.asarray(pose.rotation) * _OPTICAL_FROM_MJ).reshape(-1))
        return np.concatenate([np.asarray(pose.position, dtype=np.float64), quat])

    def set_camera_pose(self, pose: CameraPose) -> None:
        """Teleport the live camera to `pose` (kinematics only)."""
        self.data.qpos[:] = self.qpos_of(pose)
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def camera_pose(self, data: mujoco.MjData | None = None) -> CameraPose:
        d = self.data if data is None else data
        rot = d.cam_xmat[self._cam].reshape(3, 3) * _OPTICAL_FROM_MJ
        return CameraPose(d.cam_xpos[self._cam].copy(), rot)

    def qpos(self) -> np.ndarray:
        return self.data.qpos.copy()

    def scratch_data(self, qpos: np.ndarray) -> mujoco.MjData:
        """A separate MjData posed at `qpos` (kinematics only), as `Physics.scratch_data`."""
        if np.shape(qpos) != (self.model.nq,):
            raise ValueError(f"qpos has shape {np.shape(qpos)}, model has nq={self.model.nq}")
        d = mujoco.MjData(self.model)
        d.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_camlight(self.model, d)
        return d

    # --- rendering --------------------------------------------------------------------------
    def intrinsics(self, width: int, height: int) -> Intrinsics:
        f = 0.5 * height / np.tan(np.radians(self.model.cam_fovy[self._cam]) / 2)
        return Intrinsics(float(f), float(f), width / 2, height / 2, width, height)

    def render(self, width: int, height: int, data: mujoco.MjData | None = None) -> np.ndarray:
        """RGB [H, W, 3] uint8 of the camera."""
        return self._renders.rgb(self.data if data is None else data, width, height)

    def render_depth(self, width: int, height: int,
                     data: mujoco.MjData | None = None) -> np.ndarray:
        """Depth [H, W] float32, metres along the optical axis."""
        return self._renders.depth(self.data if data is None else data, width, height)

    def render_segmentation(self, width: int, height: int,
                            data: mujoco.MjData | None = None) -> np.ndarray:
        """Body id seen at each pixel [H, W] int32 (-1 where nothing is seen)."""
        return self._renders.segmentation(self.data if data is None else data, width, height)

    def close(self) -> None:
        self._renders.close()
