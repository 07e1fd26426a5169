"""Target selection: nearest demo, the final-phase average, the 12 px / 2 px x1.01 thresholds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotap.algorithms.targets import (
    TargetParams,
    choose_nearest_demo,
    final_phase_target,
    final_threshold_px,
    percentile_error_px,
)


def test_nearest_demo_by_mean_distance_over_shared_visible_points():
    n = 10
    cur = np.zeros((n, 2))
    demos = np.zeros((3, n, 2))
    demos[0, :, 0] = 5.0  # 5 px everywhere
    demos[1, :, 1] = 3.0  # 3 px everywhere ...
    demos[1, 0] = [1000.0, 0.0]  # ... except one point, invisible in that demo
    demos[2, :, 0] = 4.0
    vis = np.ones((3, n))
    vis[1, 0] = 0.0
    choice = choose_nearest_demo(cur, np.ones(n), demos, vis, TargetParams(min_common_points=5))
    assert choice.index == 1
    np.testing.assert_allclose(choice.distances, [5.0, 3.0, 4.0])


def test_a_demo_with_too_few_shared_points_cannot_be_chosen():
    n = 10
    cur_vis = np.zeros(n)
    cur_vis[:4] = 1.0  # 4 < min_common_points = 8
    choice = choose_nearest_demo(np.zeros((n, 2)), cur_vis, np.zeros((2, n, 2)), np.ones((2, n)))
    assert choice.index == -1
    assert np.isinf(choice.distances).all()


def test_final_target_is_the_visibility_weighted_mean_over_demos():
    pts = np.array([[[0.0, 0.0], [1.0, 1.0], [5.0, 5.0]],
                    [[10.0, 20.0], [3.0, 3.0], [7.0, 7.0]]])  # [D=2, N=3, 2]
    vis = np.array([[1.0, 0.0, 0.0],
                    [0.25, 1.0, 0.0]])
    goal, goal_vis = final_phase_target(pts, vis)
    np.testing.assert_allclose(goal[0], [2.0, 4.0])  # (0 * 1 + 10 * 0.25) / 1.25
    np.testing.assert_allclose(goal[1], [3.0, 3.0])  # only demo 1 sees it
    assert np.isnan(goal[2]).all()  # no demo sees it
    np.testing.assert_allclose(goal_vis, [0.625, 0.5, 0.0])


def test_percentile_error_is_the_30th_percentile_of_used_points():
    cur = np.zeros((6, 2))
    tgt = np.array([[1, 0], [2, 0], [3, 0], [4, 0], [5, 0], [100, 0]], dtype=float)
    mask = np.array([True, True, True, True, True, False])
    assert percentile_error_px(cur, tgt, mask, 30.0) == pytest.approx(2.2)  # linear interp.
    assert percentile_error_px(cur, tgt, np.zeros(6, bool), 30.0) == math.inf


def test_follow_threshold_is_strictly_below_12px():
    from robotap.algorithms.targets import ServoProgress, advance_progress, progress_threshold_px

    follow = ServoProgress("follow")
    assert 11.99 < progress_threshold_px(follow) and not 12.0 < progress_threshold_px(follow)
    assert advance_progress(follow, 11.99 < progress_threshold_px(follow), 5)[0].frame_index == 1


def test_final_threshold_grows_1_01_per_step():
    assert final_threshold_px(0) == 2.0
    assert final_threshold_px(1) == pytest.approx(2.02)
    assert final_threshold_px(100) == pytest.approx(2.0 * 1.01**100)  # 5.41 px
    # A constant 2.5 px error ends the final phase after exactly 23 steps: 2 * 1.01^22 = 2.496.
    steps = next(k for k in range(1000) if 2.5 < final_threshold_px(k))
    assert steps == 23
    custom = TargetParams(final_threshold_px=1.0, final_threshold_growth=1.1)
    assert final_threshold_px(2, custom) == pytest.approx(1.21)


def test_follow_threshold_is_fixed_by_default_and_grows_per_step_when_asked():
    from robotap.algorithms.targets import TargetParams, follow_threshold_px

    assert follow_threshold_px(50) == 12.0  # the paper's fixed 12 px
    grown = TargetParams(follow_threshold_growth=1.01)
    assert follow_threshold_px(0, grown) == 12.0
    assert abs(follow_threshold_px(22, grown) - 12.0 * 1.01 ** 22) < 1e-9  # 14.96 px


def _rotated_demos(seed: int, demos: int = 6, n: int = 40, yaw_deg: float = 15.0):
    """The same pattern ending at a different image rotation, scale and shift in each demo."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(-120, 120, (n, 2))
    ang = np.radians(rng.uniform(-yaw_deg, yaw_deg, demos))
    scale = np.exp(rng.uniform(-0.05, 0.05, demos))
    shift = rng.uniform(-10, 10, (demos, 2))
    pts = np.zeros((demos, n, 2))
    for d in range(demos):
        c, s = math.cos(ang[d]), math.sin(ang[d])
        pts[d] = base @ np.array([[c, -s], [s, c]]).T * scale[d] + [320, 240] + shift[d]
    c, s = math.cos(ang.mean()), math.sin(ang.mean())
    mean_pose = (base @ np.array([[c, -s], [s, c]]).T * np.exp(np.log(scale).mean())
                 + [320, 240] + shift.mean(axis=0))
    vis = (rng.random((demos, n)) > 0.3).astype(float)
    return pts, vis, mean_pose


@pytest.mark.parametrize("seed", range(3))
def test_registered_final_target_is_the_pattern_at_the_demos_mean_pose(seed):
    from robotap.algorithms.targets import registered_final_target

    pts, vis, mean_pose = _rotated_demos(seed)
    goal, goal_vis = registered_final_target(pts, vis)
    np.testing.assert_allclose(goal, mean_pose, atol=0.5)
    np.testing.assert_allclose(goal_vis, vis.mean(axis=0))
    # The plain mean of rotated copies, each point over other demos, is no consistent pose.
    plain, _ = final_phase_target(pts, vis)
    assert np.abs(plain - mean_pose).max() > 5.0


def test_registered_final_target_equals_the_mean_when_demos_agree():
    from robotap.algorithms.targets import registered_final_target

    pts, vis, _ = _rotated_demos(0, yaw_deg=0.0)
    pts = np.repeat(pts[:1], 6, axis=0) + np.random.default_rng(1).normal(0, 0.5, pts.shape)
    goal, _ = registered_final_target(pts, vis)
    plain, _ = final_phase_target(pts, vis)
    np.testing.assert_allclose(goal, plain, atol=0.3)


def test_progress_follows_frames_then_the_final_phase_then_ends():
    from robotap.algorithms.targets import (
        ServoProgress,
        advance_progress,
        progress_error_percentile,
        progress_threshold_px,
        start_progress,
    )

    growing = TargetParams(follow_threshold_growth=1.1, final_error_percentile=60.0)
    p = start_progress(4)
    assert p == ServoProgress("follow", 0, 0, 0)
    assert progress_threshold_px(p, growing) == 12.0
    assert progress_error_percentile(p, growing) == 30.0
    p, done = advance_progress(p, False, 4)  # an unmet step grows the frame's threshold
    assert p == ServoProgress("follow", 0, 1, 0) and not done
    assert progress_threshold_px(p, growing) == pytest.approx(13.2)
    p, _ = advance_progress(p, True, 4)
    assert p == ServoProgress("follow", 1, 0, 0)  # a new frame starts at 12 px again
    p, _ = advance_progress(p, True, 4)
    assert p == ServoProgress("follow", 2, 0, 0)
    p, _ = advance_progress(p, True, 4)
    # Frame 2 met: frame 3, the last, is the final target's, so the final phase begins.
    assert p == ServoProgress("final", 3, 0, 0)
    assert progress_threshold_px(p, growing) == 2.0
    assert progress_error_percentile(p, growing) == 60.0
    p, done = advance_progress(p, False, 4)
    assert p == ServoProgress("final", 3, 0, 1) and not done
    assert progress_threshold_px(p, growing) == pytest.approx(2.02)
    p2, done = advance_progress(p, True, 4)
    assert done and p2 == p
    # A one-frame segment goes straight to the final phase.
    assert start_progress(1).phase == "final"
    assert advance_progress(ServoProgress("follow"), True, 2)[0].phase == "final"
