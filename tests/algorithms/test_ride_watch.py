"""The ride watch: points that stay put while the camera moves sideways, far from their goals,
are left out; scene points, riders at their goals and unjudged windows are not."""

import numpy as np
import pytest

from robotap.algorithms.ride_watch import RideTrack, RideWatchParams, watch_riders, without_riders

ON = RideWatchParams(after_m=0.03, still_px=4.0, min_error_px=20.0)
STEP = np.array([0.005, 0.0])  # m sideways a frame (0.05 m/s at 10 Hz)


def _run(frames, goals, params=ON, key=(3, 0, "stage")):
    """Feed `frames` [F, N, 2] (all visible) with `goals` [N, 2]; the track and every frame's
    newly found riders."""
    track, found = RideTrack(), []
    for pts in frames:
        track, new = watch_riders(track, key, pts, np.ones(len(pts), bool), goals, STEP, params)
        found.append(new)
    return track, np.array(found)


def test_points_that_stay_put_far_from_their_goals_are_left_out_and_scene_points_are_not():
    n = 6
    start = np.stack([np.arange(n) * 30.0 + 100, np.full(n, 200.0)], axis=1)
    frames = []
    for k in range(12):
        pts = start.copy()
        pts[3:, 0] += 3.0 * k  # points 3-5 move with the scene: 3 px a frame
        pts[:3] += 0.3 * np.sin(k)  # points 0-2 ride, with a little tracker noise
        frames.append(pts)
    goals = start + [0.0, 160.0]  # every goal far below
    track, found = _run(frames, goals)
    # 0.03 m at 0.005 m a frame: the first window is judged on the 7th frame (6 steps).
    assert not found[:6].any()
    np.testing.assert_array_equal(found[6], [True, True, True, False, False, False])
    np.testing.assert_array_equal(track.riders, [True, True, True, False, False, False])
    assert track.windows >= 1 and not found[7:].any()  # found once
    vis = without_riders(np.full(n, 0.9, np.float32), track, (3, 0, "stage"))
    np.testing.assert_array_equal(vis, np.array([0, 0, 0, 0.9, 0.9, 0.9], np.float32))
    assert vis.dtype == np.float32


def test_riders_at_their_goals_stay_in():
    # The held object where the demos held it: it rides, and it is where its goal is.
    pts = np.array([[300.0, 400.0], [320.0, 410.0], [310.0, 430.0]])
    goals = pts + [5.0, -3.0]
    track, found = _run([pts] * 10, goals)
    assert not found.any() and not track.riders.any()
    # Without goals every rider counts as far.
    track, found = _run([pts] * 10, None)
    assert track.riders.all()


def test_nothing_is_judged_without_sideways_motion_or_with_the_watch_off():
    pts = np.array([[100.0, 100.0], [200.0, 100.0], [150.0, 200.0]])
    goals = pts + 100.0
    track = RideTrack()
    for _ in range(50):  # a pure zoom or turn: no lateral translation
        track, new = watch_riders(track, "k", pts, np.ones(3, bool), goals, np.zeros(2), ON)
        assert not new.any()
    assert track.windows == 0
    off = RideWatchParams()
    assert off.after_m == 0.0  # the paper: off
    track, found = _run([pts] * 20, goals, params=off)
    assert not found.any() and track.riders is None


def test_a_point_occluded_at_either_end_of_the_window_is_not_judged():
    pts = np.array([[100.0, 100.0], [200.0, 100.0], [150.0, 200.0]])
    goals = pts + 100.0
    track = RideTrack()
    seen = np.array([False, True, True])
    for k in range(7):
        vis = seen if k == 0 else np.ones(3, bool)
        track, new = watch_riders(track, "k", pts, vis, goals, STEP, ON)
    np.testing.assert_array_equal(track.riders, [False, True, True])


def test_a_new_key_starts_afresh_and_masks_nothing_of_the_old_one():
    pts = np.array([[100.0, 100.0], [200.0, 100.0], [150.0, 200.0]])
    track, _ = _run([pts] * 8, pts + 100.0, key="a")
    assert track.riders.all()
    vis = np.ones(3, np.float32)
    np.testing.assert_array_equal(without_riders(vis, track, "b"), vis)
    track, new = watch_riders(track, "b", pts, np.ones(3, bool), pts + 100.0, STEP, ON)
    assert track.key == "b" and not track.riders.any() and not new.any()
    # A query set of another size is a new memory too, never an index error.
    track, new = watch_riders(track, "b", np.zeros((5, 2)), np.ones(5, bool), None, STEP, ON)
    assert track.riders.shape == (5,)


@pytest.mark.parametrize("bad", [dict(after_m=-0.1), dict(still_px=0.0), dict(min_error_px=-1)])
def test_the_settings_are_checked(bad):
    import msgspec
    with pytest.raises(msgspec.ValidationError):
        msgspec.convert(bad, RideWatchParams)
