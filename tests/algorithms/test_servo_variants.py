"""What the ablation's variants change in the servo law (docs/ablation.md, "Why").

J-perp = J M with M = [[I, -C], [0, I]] (C: the per-axis means of the zoom/rotation/tilt
columns), so both Jacobians fit the same image motion and their solutions differ by M only:
the zoom, rotation and tilt commands are the same, and only vx, vy differ, by the centroid
shift that the raw J's zoom and rotation about the principal point would cause."""

import msgspec
import numpy as np
import pytest

from robotap.algorithms.jacobian import image_jacobian
from robotap.algorithms.servo import ServoLaw, servo_step


def _clouds(seed: int):
    rng = np.random.default_rng(seed)
    p = rng.normal(rng.uniform(-0.5, 0.5, 2), rng.uniform(0.03, 0.2), (40, 2))
    g = rng.normal(rng.uniform(-0.5, 0.5, 2), rng.uniform(0.03, 0.2), (40, 2))
    return p, g


@pytest.mark.parametrize("dof", [4, 6])
@pytest.mark.parametrize("bidirectional", [True, False])
@pytest.mark.parametrize("seed", range(5))
def test_orthogonalisation_changes_only_the_translation(dof, bidirectional, seed):
    p, g = _clouds(seed)
    perp = servo_step(p, g, ServoLaw(dof=dof, bidirectional=bidirectional, ridge=0.0))
    raw = servo_step(p, g, ServoLaw(dof=dof, bidirectional=bidirectional, ridge=0.0,
                                    orthogonalize=False))
    np.testing.assert_allclose(raw[2:], perp[2:], rtol=1e-6, atol=1e-9)
    assert np.abs(raw[:2] - perp[:2]).max() > 1e-3  # off-centre clouds: they do differ


@pytest.mark.parametrize("seed", range(5))
def test_raw_translation_compensates_the_zoom_and_rotation_about_the_centre(seed):
    # Forward solve: raw vx, vy = J-perp's (the mean error) minus the centroid motion that the
    # zoom and rotation commands cause under the raw J (their columns' means).
    p, g = _clouds(seed)
    law = ServoLaw(bidirectional=False, ridge=0.0)
    perp = servo_step(p, g, law)
    raw = servo_step(p, g, ServoLaw(bidirectional=False, ridge=0.0, orthogonalize=False))
    np.testing.assert_allclose(perp[:2], (g - p).mean(axis=0), atol=1e-9)
    centroid_motion = image_jacobian(p, 4)[:, :, 2:].mean(axis=0) @ perp[2:]
    np.testing.assert_allclose(raw[:2], perp[:2] - centroid_motion, atol=1e-9)


def test_damping_moves_a_translation_error_into_zoom_and_rotation_only_without_j_perp():
    # A small cloud far from the image centre, displaced without turning or scaling: J-perp
    # answers with translation only, damped or not; the damped raw J, whose zoom and rotation
    # columns there are nearly its translation columns, also zooms and turns.
    rng = np.random.default_rng(3)
    p = np.array([0.5, 0.3]) + rng.normal(0.0, 0.02, (40, 2))
    g = p + np.array([0.05, -0.03])
    for bidirectional in (True, False):
        exact = servo_step(p, g, ServoLaw(bidirectional=bidirectional, orthogonalize=False))
        perp = servo_step(p, g, ServoLaw(bidirectional=bidirectional, damping=1e-2))
        raw = servo_step(p, g, ServoLaw(bidirectional=bidirectional, damping=1e-2,
                                        orthogonalize=False))
        np.testing.assert_allclose(exact[2:], 0.0, atol=1e-6)
        np.testing.assert_allclose(perp[2:], 0.0, atol=1e-9)
        np.testing.assert_allclose(perp[:2], [0.05, -0.03], rtol=1e-2)
        assert np.abs(raw[2:]).max() > 0.01  # zoom or rotation for a pure translation
        assert np.abs(raw[:2] - [0.05, -0.03]).max() > 0.005


def test_damping_zero_is_the_exact_solve():
    p, g = _clouds(7)
    for law in (ServoLaw(), ServoLaw(orthogonalize=False), ServoLaw(dof=6)):
        damped = servo_step(p, g, msgspec.structs.replace(law, damping=0.0))
        np.testing.assert_array_equal(damped, servo_step(p, g, law))
        assert not np.allclose(servo_step(p, g, msgspec.structs.replace(law, damping=0.1)),
                               damped)
