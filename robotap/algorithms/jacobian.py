"""The image Jacobian of the RoboTAP controller (paper, "Robot controller" and appendix
"Controller Implementation Details").

Coordinates. The controller does not know the camera intrinsics: it assumes a 90 degree
vertical field of view and unit depth (paper, eq. `jacobian`), so pixels become *normalised
image coordinates* with the vertical axis in [-1, 1]:

    u = (x - cx) / f,   v = (y - cy) / f,   f = (H / 2) / tan(vfov / 2)

with the principal point (cx, cy) at the image centre unless configured. Only the direction of
the Jacobian matters; the gains absorb the rest.

Action frame. A command `xi` is expressed so that the image motion of a point is `J @ xi`
exactly as the paper writes J: +x moves points towards +u, +z shrinks the point cloud towards
the principal point (moves the camera away from the scene: the "zoom-out" direction of the
appendix), +rz turns points from +u towards +v. For a pinhole camera this is the *negated*
camera twist in the camera frame (x right, y down, z along the optical axis) at unit depth:
`xi = -(v_cam, w_cam)`. Mapping it onto robot axes is the arm driver's business.

DoF order: 4-DoF `(x, y, z, rz)`; 6-DoF `(x, y, z, rx, ry, rz)` (eq. `jacobian_full`).
"""

from __future__ import annotations

import math

import msgspec
import numpy as np

__all__ = [
    "CameraModel",
    "normalize_points",
    "image_jacobian",
    "orthogonalize_jacobian",
    "focal_length_px",
]


class CameraModel(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """How pixels map to the controller's normalised image coordinates.

    vertical_fov_deg: assumed vertical field of view (paper: 90, which puts the vertical axis
        in [-1, 1]).
    principal_point: (cx, cy) pixels, or None for the image centre (W / 2, H / 2): the
        trackers' convention, where pixel (0, 0) covers [0, 1) x [0, 1).
    """

    vertical_fov_deg: float = 90.0
    principal_point: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if not (0.0 < self.vertical_fov_deg < 180.0):
            raise ValueError(
                f"CameraModel.vertical_fov_deg must be in (0, 180), got {self.vertical_fov_deg}"
            )


_DEFAULT_CAMERA = CameraModel()  # frozen: safe to share as a default


def focal_length_px(image_size: tuple[int, int], camera: CameraModel) -> float:
    """The assumed focal length in pixels for an image of `image_size` = (H, W)."""
    height = float(image_size[0])
    return (height / 2.0) / math.tan(math.radians(camera.vertical_fov_deg) / 2.0)


def normalize_points(
    points: np.ndarray, image_size: tuple[int, int], camera: CameraModel = _DEFAULT_CAMERA
) -> np.ndarray:
    """Pixels to normalised image coordinates.

    points: [..., 2] (x, y) pixels. image_size: (H, W) of the image the points are in.
    Returns [..., 2] float64 (u, v); with the default 90 degree FOV, v spans [-1, 1].
    """
    height, width = image_size
    if camera.principal_point is None:
        cx, cy = width / 2.0, height / 2.0
    else:
        cx, cy = camera.principal_point
    f = focal_length_px(image_size, camera)
    out = np.asarray(points, dtype=np.float64) - np.array([cx, cy])
    out *= 1.0 / f
    return out


def image_jacobian(uv: np.ndarray, dof: int = 4) -> np.ndarray:
    """The image Jacobian of each point, stacked: [N, 2, dof].

    uv: [N, 2] normalised image coordinates.
    dof = 4, eq. (jacobian), columns (x, y, z, rz):
        [[1, 0, -u, -v],
         [0, 1, -v,  u]]
    dof = 6, eq. (jacobian_full), columns (x, y, z, rx, ry, rz):
        [[1, 0, -u, -u v,      1 + u^2, -v],
         [0, 1, -v, -1 - v^2,  u v,      u]]
    (The paper prints -1 - u^2 in row 2, column 4; the pinhole interaction matrix it comes from
    has -1 - v^2, which is what makes rx a pure tilt about the image x axis, so we use that.)
    """
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"image_jacobian: uv must be [N, 2], got shape {uv.shape}")
    u = uv[:, 0]
    v = uv[:, 1]
    n = uv.shape[0]
    if dof == 4:
        jac = np.zeros((n, 2, 4))
        jac[:, 0, 0] = 1.0
        jac[:, 1, 1] = 1.0
        jac[:, 0, 2] = -u
        jac[:, 1, 2] = -v
        jac[:, 0, 3] = -v
        jac[:, 1, 3] = u
        return jac
    if dof == 6:
        jac = np.zeros((n, 2, 6))
        jac[:, 0, 0] = 1.0
        jac[:, 1, 1] = 1.0
        jac[:, 0, 2] = -u
        jac[:, 1, 2] = -v
        uvp = u * v
        jac[:, 0, 3] = -uvp
        jac[:, 1, 3] = -1.0 - v * v
        jac[:, 0, 4] = 1.0 + u * u
        jac[:, 1, 4] = uvp
        jac[:, 0, 5] = -v
        jac[:, 1, 5] = u
        return jac
    raise ValueError(f"image_jacobian: dof must be 4 or 6, got {dof}")


def orthogonalize_jacobian(jac: np.ndarray) -> np.ndarray:
    """J-perp: Gram-Schmidt of columns 2.. against the two translation columns (appendix,
    "Computing the Jacobian"), evaluated on this point set.

    jac: [N, 2, D] stacked Jacobian from `image_jacobian` (columns 0 and 1 are the x and y
        translations: the stacked 2x2 identity).
    Returns [N, 2, D] float64: columns 0 and 1 unchanged, every other column minus its
    projection on span(col 0, col 1). Those two columns are orthogonal with squared norm N, so
    the projection is, per image axis, the column's mean over the points: for the z column it
    centres the points, which stops the solver from explaining a mean translation by zoom or
    rotation about an off-centre point cloud. The remaining columns are not orthogonalised
    among themselves (the paper does not).
    """
    jac = np.asarray(jac, dtype=np.float64)
    if jac.ndim != 3 or jac.shape[1] != 2 or jac.shape[2] < 2:
        raise ValueError(f"orthogonalize_jacobian: jac must be [N, 2, D>=2], got {jac.shape}")
    out = jac.copy()
    if jac.shape[0]:
        out[:, :, 2:] -= jac[:, :, 2:].mean(axis=0)
    return out


def camera_twist_from_action(action):
    """The camera twist an action asks for. The action frame of the Jacobian above is the
    negated camera twist (points move opposite to the camera), so this is `-action`:
    [dof] array -> [dof] array, or one component (a force P-controller's vz) -> float."""
    if np.ndim(action) == 0:
        return -float(action)
    return -np.asarray(action, dtype=np.float64)
