"""What the ablation's variants change in the servo law (docs/ablation.md, "Why").

J-perp = J M with M = [[I, -C], [0, I]] (C: the per-axis means of the zoom/rotation/tilt
columns), so both Jacobians fit the same image motion and their solutions differ by M only:
the zoom, rotation and tilt commands are the same, and only vx, vy differ, by the centroid
shift that the raw J's zoom and rotation about the principal point would cause."""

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
