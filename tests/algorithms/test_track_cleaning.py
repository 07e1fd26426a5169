"""Cleaning plan target tracks: mis-tracked demo positions are dropped, true motion is kept."""

from __future__ import annotations

import math

import numpy as np

from robotap.algorithms.track_cleaning import clean_target_tracks, consensus_final


def _demos(rng, d=4, t=10, n=30):
    """Points of one object under a per-frame camera similarity that ends at the same pose in
    every demo (up to 1 px): tracks [D, T, N, 2], visibility [D, T, N]."""
    base = rng.uniform(150, 450, (n, 2))
    tracks = np.zeros((d, t, n, 2))
    for k in range(d):
        for j in range(t):
            a = (1 - j / (t - 1)) * rng.uniform(-0.6, 0.6)
            s = 1 + (1 - j / (t - 1)) * rng.uniform(-0.5, 1.5)
            rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
            shift = (1 - j / (t - 1)) * rng.uniform(-100, 100, 2)
            tracks[k, j] = (base - 300) @ rot.T * s + 300 + shift + rng.normal(0, 1, (n, 2))
    return tracks, np.ones((d, t, n))


def test_mis_tracked_positions_are_dropped_and_true_motion_kept():
    rng = np.random.default_rng(0)
    tracks, vis = _demos(rng)
    wrong = rng.random(vis.shape) < 0.15
    jump = rng.choice([-1, 1], (*vis.shape, 2)) * rng.uniform(25, 60, (*vis.shape, 2))
    truth = tracks.copy()
    tracks = np.where(wrong[..., None], tracks + jump, tracks)
    # Where the demos' ends disagree too much, the point has no trustworthy goal: dropping it
    # everywhere is right, so those points do not count as true positions lost.
    goal, _ = consensus_final(tracks, vis)
    bad_goal = np.linalg.norm(goal - truth[:, -1].mean(axis=0), axis=1) > 4
    assert bad_goal.mean() < 0.2
    cleaned, dropped = clean_target_tracks(tracks, vis)
    assert cleaned.shape == vis.shape and cleaned.dtype == np.float32
    assert dropped == int((cleaned < 0.5).sum())
    # Nearly every jump caught (a jump can land near the truth), nearly no true point lost.
    assert (cleaned[wrong] < 0.5).mean() > 0.9
    kept = ~wrong & ~bad_goal[None, None, :]
    assert (cleaned[kept] >= 0.5).mean() > 0.97


def test_consensus_end_is_the_median_over_the_demos_that_see_the_point():
    tracks = np.zeros((3, 2, 2, 2))
    tracks[:, -1, 0] = [[10, 10], [12, 10], [500, 500]]  # one demo's end mis-tracked
    vis = np.ones((3, 2, 2))
    vis[:, -1, 1] = 0  # point 1 seen at the end by no demo
    goal, count = consensus_final(tracks, vis)
    np.testing.assert_allclose(goal[0], [12, 10])
    assert np.isnan(goal[1]).all() and list(count) == [3, 0]


def test_frames_with_too_few_points_are_left_alone():
    rng = np.random.default_rng(1)
    tracks, vis = _demos(rng, n=5)
    tracks[0, 0, 0] += 80
    cleaned, dropped = clean_target_tracks(tracks, vis, min_points=6)
    assert dropped == 0 and (cleaned == 1).all()
