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


def run(steps: list[tuple[float, float]], params: RotationWatchParams) -> list[RotationWatch]:
    state, out = RotationWatch(), []
    for commanded, observed in steps:
        state = watch_rotation(state, commanded, observed, params)
        out.append(state)
    return out


def test_points_that_do_not_turn_hold_the_rotation_once_enough_was_commanded():
    params = RotationWatchParams(after_rad=1.0, min_ratio=0.3)
    # 0.02 rad a step commanded, the pattern turning 10 % of it: held at the 50th step.
    states = run([(0.02, 0.002)] * 60, params)
    held = [s.held for s in states]
    assert held.index(True) == 49 and all(held[49:])
    assert states[-1].commanded_rad == pytest.approx(1.0)  # nothing added once held
    assert states[-1].ratio() == pytest.approx(0.1)


def test_points_that_turn_with_the_camera_never_hold_it_whatever_the_direction():
    params = RotationWatchParams(after_rad=1.0, min_ratio=0.3)
    # Commands that change direction, the pattern following each step at 80 %.
    steps = [(0.02 * (1 if (k // 10) % 2 else -1),) * 2 for k in range(200)]
    states = run([(c, 0.8 * o) for c, o in steps], params)
    assert not any(s.held for s in states)
    assert states[-1].ratio() == pytest.approx(0.8)
    # The same commands with a pattern that stays put (the signed sum would cancel): held.
    assert run([(c, 0.0) for c, _ in steps], params)[-1].held


def test_the_watch_is_off_at_zero_and_skips_unmeasured_steps():
    assert run([(0.05, 0.0)] * 100, RotationWatchParams(after_rad=0.0))[-1] == RotationWatch()
    states = run([(0.05, float("nan"))] * 100, RotationWatchParams(after_rad=1.0))
    assert states[-1] == RotationWatch()


def test_points_that_ride_with_the_camera_are_told_apart_once_the_scene_has_moved():
    from robotap.algorithms.rotation_watch import moving_with_the_scene
    params = RotationWatchParams(after_rad=1.0, still_fraction=0.2, still_after_px=10.0)
    # Too little motion to tell: every point counts.
    assert moving_with_the_scene(np.array([0.0, 1.0, 9.0]), params).all()
    # The scene's points moved 40-60 px, the held object's 1-3 px (tracker jitter).
    path = np.array([1.0, 2.0, 3.0, 40.0, 50.0, 55.0, 60.0, 45.0, 52.0, 58.0])
    assert moving_with_the_scene(path, params).tolist() == [False] * 3 + [True] * 7
    assert moving_with_the_scene(np.zeros(0), params).shape == (0,)
