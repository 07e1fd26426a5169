"""The RoboTAP visual-servo law (paper eq. `velocity_controller`):

    v_vs = 1/2 ( argmin_v ||J⊥_p v - (g - p)||^2  -  argmin_v ||J⊥_g v - (p - g)||^2 )

p: current detections, g: goal locations, J⊥: the image Jacobian evaluated on that point set
with the z/rotation columns orthogonalised against translation (`jacobian.py`). The second,
*inverse* solve treats the goal points as the controllable ones and moves them toward the
current detections; averaging the two cancels the zoom-out bias that pixel noise puts into the
single solve (appendix "Statistical Bias and the Jacobian"). Switches for the paper's ablation:
single-directional update, no orthogonalisation, 6 DoF.

Units: `raw` velocities are in the Jacobian's units (normalised image coordinates at unit
depth, radians); the gains turn them into the arm's command units (m/s, rad/s) in the action
frame described in `jacobian.py`.
"""

from __future__ import annotations

from typing import Annotated, Literal, NamedTuple

import msgspec
import numpy as np

from robotap.algorithms.jacobian import (
    CameraModel,
    focal_length_px,
    image_jacobian,
    normalize_points,
    orthogonalize_jacobian,
)
from robotap.algorithms.point_selection import (
    PointSelection,
    PointSelectionParams,
    select_servo_points,
)
from robotap.algorithms.rotation_watch import RotationWatchParams

__all__ = [
    "ServoLaw",
    "ServoGains",
    "ServoParams",
    "ServoResult",
    "solve_servo_lstsq",
    "servo_step",
    "bidirectional_servo_step",
    "servo_velocity",
    "gain_vector",
    "gate_approach",
]


class ServoLaw(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Which variant of the law (the paper's ablation table compares them).

    dof: 4 (x, y, z, rz; the paper's controller) or 6 (adds the tilts rx, ry).
    bidirectional: average the forward and the inverse solve (False: forward solve only).
    orthogonalize: use J⊥ (False: the raw J).
    ridge: Tikhonov term of the normal equations on the zoom, rotation and tilt entries,
        relative to trace(JᵀJ)/dof (see `solve_servo_lstsq`).
    damping: Levenberg-Marquardt damping on *every* entry, translations included, relative to
        trace(JᵀJ)/dof: the damped least squares of the visual-servoing literature. 0 (the
        default) solves exactly. With J⊥ it only shrinks each axis; with the raw J, whose zoom
        and rotation columns are nearly the translation columns for a small, off-centre point
        cloud, it moves part of a translation error into zoom and rotation (the failure the
        paper's orthogonalisation is there to prevent).
    """

    dof: Literal[4, 6] = 4
    bidirectional: bool = True
    orthogonalize: bool = True
    ridge: Annotated[float, msgspec.Meta(ge=0.0)] = 1e-6
    damping: Annotated[float, msgspec.Meta(ge=0.0)] = 0.0


_DEFAULT_LAW = ServoLaw()  # frozen: safe to share as a default


class ServoGains(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Command per unit of raw servo velocity, per axis group.

    translation: x and y (m/s per normalised-image unit at unit depth).
    z: the z axis; None means `translation`.
    rotation: rz (rad/s per rad).
    tilt: rx and ry (6-DoF only); None means `rotation`.
    """

    translation: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 0.5
    z: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] | None = None
    rotation: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 0.5
    tilt: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] | None = None


class ServoParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """law, gains, selection, camera: see their types.

    approach_gate_px: an extension (0, off, in the paper's controller): the approach (the
        zoom-in, -z in the action frame) is scaled by max(0, 1 - e / approach_gate_px), e the
        lateral correction the law commands (its x, y output) in image pixels, so the camera
        closes in only as fast as the points come onto their goals. A retreat (+z) is never
        gated. See `gate_approach`.
    contact_guard_n: an extension (0, off, in the paper): above this force at the F/T sensor
        the servo's command loses its push into the contact and backs off from it at
        `contact_backoff_mps_per_n` per newton over (`algorithms.contact_guard`).
    rotation_watch: an extension (off in the paper): rz held at zero for the rest of a stage
        whose points do not turn when the camera does (`algorithms.rotation_watch`).
    """

    law: ServoLaw = ServoLaw()
    gains: ServoGains = ServoGains()
    selection: PointSelectionParams = PointSelectionParams()
    camera: CameraModel = CameraModel()
    approach_gate_px: Annotated[float, msgspec.Meta(ge=0.0)] = 0.0
    contact_guard_n: Annotated[float, msgspec.Meta(ge=0.0)] = 0.0
    contact_backoff_mps_per_n: Annotated[float, msgspec.Meta(ge=0.0, le=0.1)] = 0.002
    rotation_watch: RotationWatchParams = RotationWatchParams()


_DEFAULT_SERVO = ServoParams()  # frozen: safe to share as a default


class ServoResult(NamedTuple):
    """velocity: [dof] float64, gains applied, before limits; zeros when `reason` is set.
    raw: [dof] float64, the law's output before gains (zeros when `reason` is set).
    selection: which points were used.
    reason: '' when there is a command, else why the command is zero."""

    velocity: np.ndarray
    raw: np.ndarray
    selection: PointSelection
    reason: str


def gain_vector(gains: ServoGains, dof: int) -> np.ndarray:
    """[dof] per-axis gains in the DoF order of `jacobian.py`."""
    kz = gains.translation if gains.z is None else gains.z
    kt = gains.rotation if gains.tilt is None else gains.tilt
    if dof == 4:
        return np.array([gains.translation, gains.translation, kz, gains.rotation])
    if dof == 6:
        return np.array([gains.translation, gains.translation, kz, kt, kt, gains.rotation])
    raise ValueError(f"gain_vector: dof must be 4 or 6, got {dof}")


def gate_approach(velocity: np.ndarray, lateral_px: float, gate_px: float) -> np.ndarray:
    """The approach held back while the points are off their goals sideways.

    velocity: [dof] action-frame command (index 2 is z, +z the zoom-out); lateral_px: the
    lateral error in pixels (>= 0); gate_px: where the approach stops (0: no gate). Returns a
    [dof] copy whose z, when it approaches (< 0), is scaled by max(0, 1 - lateral_px / gate_px).

    Why: the law's z comes from the zoom error alone, so a camera that lags sideways (an arm
    under impedance control, a perception delay) still descends at the speed limit; an insert
    that comes down 20 mm off the hole's axis jams on its rim. Stopping the approach until the
    lateral error is small turns the descent into align-then-approach, as a person would.
    """
    out = np.array(velocity, dtype=np.float64)
    if gate_px > 0.0 and out[2] < 0.0:
        out[2] *= max(0.0, 1.0 - float(lateral_px) / gate_px)
    return out


def _normal_equations(
    jac: np.ndarray, error: np.ndarray, ridge: float, damping: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    d = jac.shape[2]
    a = jac.reshape(-1, d)
    ata = a.T @ a
    atb = a.T @ error.reshape(-1)
    # Ridge on the zoom/rotation/tilt entries only: the translation columns always have squared
    # norm N and need none, and leaving them alone keeps vx, vy exactly the mean error.
    scale = np.trace(ata) / d
    lam = ridge * scale + 1e-300
    diag = ata.reshape(-1)[:: d + 1] + damping * scale
    ata.reshape(-1)[:: d + 1] = diag
    ata.reshape(-1)[2 * (d + 1) :: d + 1] = diag[2:] + lam
    return ata, atb


def solve_servo_lstsq(jac: np.ndarray, error: np.ndarray, ridge: float = 1e-6,
                      damping: float = 0.0) -> np.ndarray:
    """argmin_v ||J v - e||^2 over the stacked points.

    jac: [N, 2, D]; error: [N, 2] (same units as J's rows). Returns [D] float64.

    Normal equations with a small ridge rather than an SVD lstsq: D is 4 or 6, so JᵀJ is a tiny
    matrix and one `solve` costs microseconds. After orthogonalisation JᵀJ is (block-)diagonal
    with entries N (translations) and ~N·spread² (zoom, rotation), so its conditioning is only bad
    when the point cloud collapses to a point; there zoom and rotation are genuinely unobservable,
    and a ridge relative to trace(JᵀJ)/D on those columns shrinks them to zero instead of
    amplifying pixel noise into huge z/rz commands. With 1e-6 the shrink is about
    lam / (N spread²) ≈ 0.5e-6 / spread²: 3 % for a cloud of 1 px radius in a 480 px image
    (spread² ≈ 1.7e-5), 0.03 % at 10 px, so it never biases a solve on a usable point set.
    """
    ata, atb = _normal_equations(jac, error, ridge, damping)
    return np.linalg.solve(ata, atb)


def _jacobian(uv: np.ndarray, law: ServoLaw) -> np.ndarray:
    jac = image_jacobian(uv, law.dof)
    return orthogonalize_jacobian(jac) if law.orthogonalize else jac


def servo_step(p_uv: np.ndarray, g_uv: np.ndarray, law: ServoLaw = _DEFAULT_LAW) -> np.ndarray:
    """The servo law on normalised coordinates of the used points only, unit gain.

    p_uv: [N, 2] current points, g_uv: [N, 2] goal points (normalised image coordinates).
    Returns [dof] float64: the bidirectional update of eq. (velocity_controller), or with
    `law.bidirectional = False` the single solve of eq. (simple_velocity_controller).
    """
    e = g_uv - p_uv
    if not law.bidirectional:
        v = solve_servo_lstsq(_jacobian(p_uv, law), e, law.ridge, law.damping)
    else:
        # Forward solve with J at p towards g, inverse solve with J at g towards p: one
        # batched solve of both 4x4 (6x6) systems.
        a_p, b_p = _normal_equations(_jacobian(p_uv, law), e, law.ridge, law.damping)
        a_g, b_g = _normal_equations(_jacobian(g_uv, law), -e, law.ridge, law.damping)
        both = np.linalg.solve(np.stack((a_p, a_g)), np.stack((b_p, b_g))[..., None])[..., 0]
        v = 0.5 * (both[0] - both[1])
    return v


def bidirectional_servo_step(
    p_uv: np.ndarray, g_uv: np.ndarray, law: ServoLaw = _DEFAULT_LAW
) -> np.ndarray:
    """Eq. (velocity_controller): `servo_step` with the bidirectional update forced on."""
    if not law.bidirectional:
        law = msgspec.structs.replace(law, bidirectional=True)
    return servo_step(p_uv, g_uv, law)


def servo_velocity(
    points: np.ndarray,
    visibility: np.ndarray,
    goal_points: np.ndarray,
    goal_visibility: np.ndarray,
    image_size: tuple[int, int],
    params: ServoParams = _DEFAULT_SERVO,
) -> ServoResult:
    """One servo step from tracker output: point selection, J⊥ at p and g, both solves, gains.

    points, goal_points: [N, 2] float pixels (x, y) of the image of size `image_size` = (H, W).
    visibility, goal_visibility: [N] in [0, 1].
    Never returns a non-finite velocity: too few usable points, or a solve that fails, give a
    zero velocity and a reason.
    """
    dof = params.law.dof
    zeros = np.zeros(dof)
    selection = select_servo_points(
        points, visibility, goal_points, goal_visibility, params.selection
    )
    if selection.reason:
        return ServoResult(zeros, zeros, selection, selection.reason)
    mask = selection.mask
    p_uv = normalize_points(np.asarray(points)[mask], image_size, params.camera)
    g_uv = normalize_points(np.asarray(goal_points)[mask], image_size, params.camera)
    try:
        raw = servo_step(p_uv, g_uv, params.law)
    except np.linalg.LinAlgError as exc:
        return ServoResult(zeros, zeros, selection, f"servo solve failed: {exc}")
    if not np.isfinite(raw).all():
        return ServoResult(zeros, zeros, selection, f"servo solve gave a non-finite result {raw}")
    velocity = raw * gain_vector(params.gains, dof)
    if params.approach_gate_px > 0.0:
        lateral_px = float(np.hypot(raw[0], raw[1])) * focal_length_px(image_size, params.camera)
        velocity = gate_approach(velocity, lateral_px, params.approach_gate_px)
    return ServoResult(velocity, raw, selection, "")
