"""Point selection: top 30 % by summed visibility, visible in both frames, a minimum count."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotap.algorithms.point_selection import PointSelectionParams, select_servo_points


def _pts(n):
    return np.arange(2 * n, dtype=np.float64).reshape(n, 2)


def test_keeps_the_top_fraction_by_summed_visibility():
    n = 10
    cur = np.array([0.9, 0.6, 1.0, 0.7, 0.55, 0.95, 0.8, 0.2, 1.0, 0.65])
    tgt = np.array([0.9, 1.0, 0.4, 0.9, 1.0, 0.95, 0.85, 1.0, 1.0, 0.9])
    # sums:          1.8  1.6  (tgt 0.4 < 0.5)  1.6  1.55  1.9  1.65  (cur 0.2)  2.0  1.55
    params = PointSelectionParams(top_fraction=0.3, min_points=2)
    sel = select_servo_points(_pts(n), cur, _pts(n), tgt, params)
    assert sel.reason == ""
    assert sel.count == 3  # ceil(0.3 * 10)
    np.testing.assert_array_equal(np.flatnonzero(sel.mask), [0, 5, 8])


def test_ties_keep_the_lower_index_and_never_pick_invisible_points():
    n = 10
    vis = np.ones(n)
    vis[[1, 4]] = 0.3
    sel = select_servo_points(_pts(n), vis, _pts(n), np.ones(n),
                               PointSelectionParams(top_fraction=0.3, min_points=2))
    np.testing.assert_array_equal(np.flatnonzero(sel.mask), [0, 2, 3])


def test_at_least_min_points_when_the_fraction_is_smaller():
    n = 20  # 30 % is 6 < 8
    sel = select_servo_points(_pts(n), np.ones(n), _pts(n), np.ones(n), PointSelectionParams())
    assert sel.count == 8
    np.testing.assert_array_equal(np.flatnonzero(sel.mask), np.arange(8))


def test_fewer_than_min_points_means_no_command_with_reason():
    n = 128
    cur = np.zeros(n)
    cur[:7] = 1.0
    sel = select_servo_points(_pts(n), cur, _pts(n), np.ones(n), PointSelectionParams())
    assert sel.count == 0 and not sel.mask.any()
    assert sel.reason == ("only 7 of 128 points visible in both the current and the target frame "
                          "(need 8)")


def test_non_finite_points_and_visibilities_are_unusable():
    n = 12
    cur_pts = _pts(n)
    cur_pts[0, 0] = math.nan
    tgt_pts = _pts(n)
    tgt_pts[1, 1] = math.inf
    vis = np.ones(n)
    vis[2] = math.nan
    sel = select_servo_points(cur_pts, vis, tgt_pts, np.ones(n),
                               PointSelectionParams(top_fraction=1.0, min_points=2))
    np.testing.assert_array_equal(np.flatnonzero(~sel.mask), [0, 1, 2])


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match="shapes disagree"):
        select_servo_points(_pts(5), np.ones(4), _pts(5), np.ones(5))


def _similar_scene(rng, n=60, angle=0.7, scale=2.5, outlier_share=0.3):
    src = rng.uniform(0, 640, (n, 2))
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    dst = (src - 320) @ rot.T * scale + [300, 200] + rng.normal(0, 1, (n, 2))
    wrong = rng.random(n) < outlier_share
    dst[wrong] += rng.choice([-1, 1], (wrong.sum(), 2)) * rng.uniform(30, 90, (wrong.sum(), 2))
    return src, dst, wrong


@pytest.mark.parametrize("seed", range(5))
def test_similarity_inliers_find_the_points_that_move_differently(seed):
    from robotap.algorithms.point_selection import similarity_inliers

    src, dst, wrong = _similar_scene(np.random.default_rng(seed))
    inliers = similarity_inliers(src, dst, 8.0, 3.0, 3)
    assert not (inliers & wrong).any()
    assert inliers[~wrong].all()


def test_outlier_rejection_keeps_only_consistent_points_and_is_off_by_default():
    src, dst, wrong = _similar_scene(np.random.default_rng(7), n=40)
    vis = np.ones(40)
    plain = select_servo_points(src, vis, dst, vis, PointSelectionParams(top_fraction=1.0))
    assert plain.mask.all()
    robust = select_servo_points(
        src, vis, dst, vis, PointSelectionParams(top_fraction=1.0, reject_outliers=True))
    assert robust.reason == ""
    np.testing.assert_array_equal(robust.mask, ~wrong)
