import math

import numpy as np
import pytest

from robotap.algorithms.rotation_watch import (
    RotationWatch,
    RotationWatchParams,
    pattern_rotation,
    watch_rotation,
)


def turned(points: np.ndarray, angle: float, shift=(0.0, 0.0)) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    centre = points.mean(axis=0)
    return (points - centre) @ np.array([[c, s], [-s, c]]) + centre + np.asarray(shift)


def test_pattern_rotation_measures_the_turn_about_the_centroid_whatever_the_shift():
    rng = np.random.default_rng(3)
    p = rng.uniform(0, 100, (12, 2))
    for angle in (-0.4, -0.01, 0.0, 0.02, 0.3):
        got = pattern_rotation(p, turned(p, angle, shift=(7.0, -3.0)))
        assert got == pytest.approx(angle, abs=1e-9)
    # +x towards +y is positive (the Jacobian's +rz in image coordinates, y down).
    assert pattern_rotation(np.array([[1.0, 0], [-1, 0], [0, 0.5]]),
                            np.array([[0.0, 1], [0, -1], [-0.5, 0]])) == pytest.approx(math.pi / 2)


def test_pattern_rotation_is_undefined_without_a_pattern():
    assert math.isnan(pattern_rotation(np.zeros((2, 2)), np.ones((2, 2))))
    assert math.isnan(pattern_rotation(np.full((5, 2), 3.0), np.full((5, 2), 4.0)))
    with pytest.raises(ValueError, match=r"\[N, 2\]"):
        pattern_rotation(np.zeros((4, 2)), np.zeros((3, 2)))


def test_a_window_is_judged_once_its_net_rotation_reaches_after_rad():
    params = RotationWatchParams(after_rad=0.3, min_ratio=0.3)
    open_ = RotationWatch()
    assert watch_rotation(open_, 0.29, 0.0, params) is None  # still open
    assert watch_rotation(open_, -0.5, float("nan"), params) is None  # nothing measured
    held = watch_rotation(open_, 0.4, 0.04, params)
    assert held.held and held.ratio() == pytest.approx(0.1) and held.windows == 1
    # Once held it stays, whatever comes next.
    assert watch_rotation(held, 0.4, 0.4, params) is held


def test_points_that_turn_with_the_camera_pass_in_either_direction():
    params = RotationWatchParams(after_rad=0.3, min_ratio=0.3)
    for commanded in (0.35, -0.35):
        judged = watch_rotation(RotationWatch(), commanded, 0.8 * commanded, params)
        assert not judged.held and judged.ratio() == pytest.approx(0.8)
    # Turning the other way is no following either.
    assert watch_rotation(RotationWatch(), 0.35, -0.35, params).held


def test_the_watch_is_off_at_zero():
    off = RotationWatchParams(after_rad=0.0)
    assert watch_rotation(RotationWatch(), 5.0, 0.0, off) == RotationWatch()


def test_pattern_rotation_ignores_an_outlier():
    rng = np.random.default_rng(5)
    p = rng.uniform(0, 40, (15, 2))
    q = turned(p, 0.2)
    q[3] += (30.0, -25.0)  # a tracker's jump
    assert pattern_rotation(p, q) == pytest.approx(0.2, abs=0.03)


def test_points_that_ride_with_the_camera_are_told_apart_once_the_scene_has_moved():
    from robotap.algorithms.rotation_watch import moving_with_the_scene
    params = RotationWatchParams(after_rad=1.0, still_fraction=0.2, still_after_px=10.0)
    # Too little motion to tell: every point counts.
    assert moving_with_the_scene(np.array([0.0, 1.0, 9.0]), params).all()
    # The scene's points moved 40-60 px, the held object's 1-3 px (tracker jitter).
    path = np.array([1.0, 2.0, 3.0, 40.0, 50.0, 55.0, 60.0, 45.0, 52.0, 58.0])
    assert moving_with_the_scene(path, params).tolist() == [False] * 3 + [True] * 7
    assert moving_with_the_scene(np.zeros(0), params).shape == (0,)
