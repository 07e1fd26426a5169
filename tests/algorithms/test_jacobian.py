"""Image Jacobian, normalisation and Gram-Schmidt (paper eqs. jacobian, jacobian_full)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotap.algorithms.jacobian import (
    CameraModel,
    focal_length_px,
    image_jacobian,
    normalize_points,
    orthogonalize_jacobian,
)
from robotap.algorithms.point_cloud_camera import move_camera


def test_normalisation_puts_vertical_axis_in_unit_range():
    size = (480, 640)
    uv = normalize_points(np.array([[320.0, 240.0], [320.0, 0.0], [320.0, 480.0], [0.0, 240.0]]),
                          size)
    np.testing.assert_allclose(uv, [[0, 0], [0, -1], [0, 1], [-640 / 480, 0]], atol=1e-12)


def test_normalisation_with_configured_fov_and_principal_point():
    cam = CameraModel(vertical_fov_deg=60.0, principal_point=(300.0, 200.0))
    f = 240.0 / math.tan(math.radians(30.0))
    assert focal_length_px((480, 640), cam) == pytest.approx(f)
    uv = normalize_points(np.array([[300.0 + f, 200.0 - 2 * f]]), (480, 640), cam)
    np.testing.assert_allclose(uv, [[1.0, -2.0]], atol=1e-12)
    with pytest.raises(ValueError, match="vertical_fov_deg"):
        CameraModel(vertical_fov_deg=180.0)


def test_four_dof_jacobian_is_the_papers():
    jac = image_jacobian(np.array([[0.3, -0.2]]), 4)
    np.testing.assert_allclose(jac[0], [[1, 0, -0.3, 0.2], [0, 1, 0.2, 0.3]])


def test_six_dof_jacobian_matches_four_dof_columns_and_formula():
    u, v = 0.3, -0.2
    jac6 = image_jacobian(np.array([[u, v]]), 6)[0]
    np.testing.assert_allclose(
        jac6, [[1, 0, -u, -u * v, 1 + u * u, -v], [0, 1, -v, -1 - v * v, u * v, u]]
    )
    jac4 = image_jacobian(np.array([[u, v]]), 4)[0]
    np.testing.assert_allclose(jac6[:, [0, 1, 2, 5]], jac4)


@pytest.mark.parametrize("dof", [4, 6])
def test_jacobian_predicts_pinhole_motion_at_unit_depth(dof):
    """J @ xi is the first-order image motion of points at depth 1 when the camera moves with
    action xi: checks every sign and the action-frame convention against a pinhole camera."""
    rng = np.random.default_rng(3)
    uv = rng.uniform(-0.6, 0.6, (20, 2))
    pts = np.c_[uv, np.ones(20)]
    jac = image_jacobian(uv, dof)
    eps = 1e-6
    for axis in range(dof):
        xi = np.zeros(dof)
        xi[axis] = 1.0
        moved = move_camera(pts, xi, eps)
        motion = (moved[:, :2] / moved[:, 2:3] - uv) / eps
        np.testing.assert_allclose(motion, jac[:, :, axis], atol=1e-4, err_msg=f"axis {axis}")


def test_orthogonalised_columns_are_orthogonal_to_translation():
    rng = np.random.default_rng(0)
    uv = rng.uniform(0.2, 0.9, (50, 2))  # an off-centre cloud: raw columns correlate strongly
    for dof in (4, 6):
        jac = image_jacobian(uv, dof)
        perp = orthogonalize_jacobian(jac)
        a = perp.reshape(-1, dof)
        raw = jac.reshape(-1, dof)
        np.testing.assert_array_equal(perp[:, :, :2], jac[:, :, :2])
        np.testing.assert_allclose(a[:, :2].T @ a[:, 2:], 0.0, atol=1e-10)
        assert np.abs(raw[:, :2].T @ raw[:, 2:]).max() > 5.0
        # Same as the explicit projection onto span(translation columns).
        t = raw[:, :2]
        coef, *_ = np.linalg.lstsq(t, raw[:, 2:], rcond=None)
        np.testing.assert_allclose(a[:, 2:], raw[:, 2:] - t @ coef, atol=1e-12)
    # 4-DoF: z (centred points) and rz (their perpendiculars) also end up orthogonal.
    a4 = orthogonalize_jacobian(image_jacobian(uv, 4)).reshape(-1, 4)
    assert abs(a4[:, 2] @ a4[:, 3]) < 1e-10


def test_shape_errors_are_explicit():
    with pytest.raises(ValueError, match=r"\[N, 2\]"):
        image_jacobian(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="dof must be 4 or 6"):
        image_jacobian(np.zeros((3, 2)), 5)
    with pytest.raises(ValueError, match="orthogonalize_jacobian"):
        orthogonalize_jacobian(np.zeros((3, 4)))
