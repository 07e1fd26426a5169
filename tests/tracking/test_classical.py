"""Classical tracker: accuracy on generated videos with exact tracks, cross-video queries,
occlusion, and the protocol's contract."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from robotap.algorithms.tapvid_metrics import compute_tapvid_metrics, visible_from_logits
from robotap.tracking.classical import (
    ClassicalTracker,
    ClassicalTrackerConfig,
    logits_from_visibility,
)
from robotap.tracking.classical_keypoints import load_keypoints
from robotap.tracking.protocol import QueryFeatures, Tracker
from robotap.tracking.video_io import plane_texture, synthetic_plane_video


def _metrics(queries, gt_tracks, gt_occluded, tracks, occluded, mode="first"):
    m = compute_tapvid_metrics(queries[None], gt_occluded[None], gt_tracks[None], occluded[None],
                               tracks[None], mode)
    return {k: float(v[0]) for k, v in m.items()}


def _first_visible_queries(video):
    n = video.tracks.shape[0]
    first = np.argmax(~video.occluded, axis=1)
    idx = np.arange(n)
    return np.stack([first, video.tracks[idx, first, 1], video.tracks[idx, first, 0]],
                    axis=-1).astype(np.float32)


def test_is_a_tracker():
    tracker = ClassicalTracker()
    assert isinstance(tracker, Tracker)
    assert tracker.name == "classical"
    assert tracker.fingerprint() == ClassicalTracker().fingerprint()
    assert tracker.fingerprint() != ClassicalTracker(ClassicalTrackerConfig(patch_radius_px=6)).fingerprint()


@pytest.fixture(scope="module")
def plane_video():
    return synthetic_plane_video(num_frames=16, height=192, width=192, num_points=24, seed=3)


def test_offline_tracks_a_moving_plane_through_an_occluder(plane_video):
    v = plane_video
    assert v.occluded.any() and (~v.occluded).any()
    q = _first_visible_queries(v)
    tracks, occ_logits, expd_logits = ClassicalTracker().track_offline(v.frames, q)
    assert tracks.shape == v.tracks.shape and occ_logits.shape == v.occluded.shape
    predicted_occluded = ~visible_from_logits(occ_logits, expd_logits)
    m = _metrics(q, v.tracks, v.occluded, tracks, predicted_occluded)
    assert m["pts_within_4"] > 0.9, m
    assert m["occlusion_accuracy"] > 0.9, m
    assert m["average_jaccard"] > 0.75, m
    # Frames the occluder bar hides must mostly be called occluded (LK alone would follow it).
    hidden = v.occluded[:, 1:]
    assert predicted_occluded[:, 1:][hidden].mean() > 0.7
    # At its query frame a point is exactly where it was asked for and visible.
    t0 = q[:, 0].astype(int)
    np.testing.assert_allclose(tracks[np.arange(len(q)), t0], q[:, [2, 1]], atol=1e-4)
    assert not predicted_occluded[np.arange(len(q)), t0].any()


def _two_recordings(frames, texture_seed, seed, gain, noise, t_demo):
    """The same plane filmed twice: a demo (other motion, darker, noisy) and a second video;
    the demo's visible points at frame t_demo as (t, y, x) queries."""
    texture = plane_texture(384, np.random.default_rng(texture_seed))
    demo = synthetic_plane_video(frames, 192, 192, 24, seed=seed, texture=texture, gain=gain,
                                 noise_std=noise, occluder=False)
    other = synthetic_plane_video(frames, 192, 192, seed=seed + 1, texture=texture,
                                  occluder=False, plane_points=demo.plane_points, motion=1.5)
    keep = ~demo.occluded[:, t_demo]
    q = np.stack([np.full(keep.sum(), t_demo), demo.tracks[keep, t_demo, 1],
                  demo.tracks[keep, t_demo, 0]], axis=-1).astype(np.float32)
    return demo, other, keep, q


def test_track_video_keeps_its_keypoints_for_the_next_tracking_of_the_video(tmp_path, caplog):
    # The plan builder tracks each demo twice (its dense points, then extra ones): the second
    # pass reads the first one's SIFT keypoints instead of detecting again, and gets the
    # tracks it would have got detecting them.
    demo, other, keep, q = _two_recordings(10, 5, 21, 0.85, 2.0, 4)
    tracker = ClassicalTracker()
    first, second = tracker.query_features(demo.frames, q[::2]), tracker.query_features(demo.frames, q[1::2])
    start = lambda f: np.full(f.count, 3)  # noqa: E731
    plain = [tracker.track_video(other.frames, f, start(f), np.zeros(f.count, bool))
             for f in (first, second)]
    store = tmp_path / "keypoints" / "other.npz"
    stored = tracker.track_video(other.frames, first, start(first), np.zeros(first.count, bool),
                                 keypoints=store)
    with np.load(store) as z:
        searched = len(z["frames"])  # the frames the first pass searched
    assert searched > 0
    detected = []
    real_detect = tracker._detect
    tracker._detect = lambda *a, **k: detected.append(1) or real_detect(*a, **k)
    again = tracker.track_video(other.frames, second, start(second),
                                np.zeros(second.count, bool), keypoints=store)
    tracker._detect = real_detect
    for (pts, vis), (pts_k, vis_k) in zip(plain, [stored, again], strict=True):
        assert np.array_equal(pts, pts_k) and np.array_equal(vis, vis_k)
    # Only frames the first pass never searched are detected, and then kept too.
    with np.load(store) as z:
        assert len(detected) == len(z["frames"]) - searched
    assert len(detected) < other.frames.shape[0] - searched
    # A damaged file is named, then detected again: the same tracks.
    store.write_bytes(b"not an npz")
    with caplog.at_level("WARNING"):
        damaged = tracker.track_video(other.frames, second, start(second),
                                      np.zeros(second.count, bool), keypoints=store)
    assert "unreadable" in caplog.text and str(store) in caplog.text
    assert np.array_equal(damaged[0], plain[1][0]) and np.array_equal(damaged[1], plain[1][1])
    # A file whose frames lie outside the video does not fit it (read as none, named).
    caplog.clear()
    with caplog.at_level("WARNING"):
        assert load_keypoints(store, other.frames.shape[0]) != {}
        assert load_keypoints(store, 2) == {}
    assert "do not fit a video of 2 frames" in caplog.text


def test_online_cross_video_queries_are_found_in_another_video():
    # The same plane filmed twice: the demo (other motion, darker, noisy) gives the queries, the
    # live video is tracked frame by frame from its first frame on.
    demo, live, keep, q = _two_recordings(12, 7, 11, 0.8, 3.0, t_demo=6)
    tracker = ClassicalTracker()
    features = tracker.query_features(demo.frames, q)
    tracker.set_queries(features)
    points, visibility = zip(*(tracker.step(frame) for frame in live.frames), strict=True)
    tracks = np.stack(points, axis=1)
    visible = np.stack(visibility, axis=1) > 0.5
    gt, gt_occ = live.tracks[keep], live.occluded[keep]
    err = np.linalg.norm(tracks - gt, axis=-1)
    both = visible & ~gt_occ
    assert both.sum() > 0.8 * (~gt_occ).sum()
    assert np.mean(err[both] < 2.0) > 0.9
    # Not a trivial pass: live and demo differ by far more than the tolerance.
    assert np.median(np.linalg.norm(live.tracks[keep, 0] - q[:, [2, 1]], axis=-1)) > 10


@pytest.mark.parametrize(("angle_deg", "scale"), [(30.0, 1.2), (-60.0, 0.8)])
def test_acquisition_under_rotation_and_scale(angle_deg, scale):
    image = plane_texture(224, np.random.default_rng(5))
    m = cv2.getRotationMatrix2D((111.5, 111.5), angle_deg, scale)  # pixel-centre coordinates
    live = cv2.warpAffine(image, m, (224, 224), borderValue=(40, 40, 40))
    xy = np.random.default_rng(1).uniform(80, 144, (12, 2))  # raster (x, y)
    q = np.c_[np.zeros(12), xy[:, 1], xy[:, 0]].astype(np.float32)
    gt = np.c_[xy - 0.5, np.ones(12)] @ m.T + 0.5
    tracker = ClassicalTracker()
    tracker.set_queries(tracker.query_features(image[None], q))
    points, visibility = tracker.step(live)
    found = visibility > 0.5
    assert found.sum() >= 10
    assert np.max(np.linalg.norm(points[found] - gt[found], axis=1)) < 1.0


def test_logits_reproduce_the_visibility_decision():
    v = np.array([0.02, 0.2, 0.40, 0.55, 0.7, 0.98], np.float32)
    occ, expd = logits_from_visibility(v)
    np.testing.assert_array_equal(visible_from_logits(occ, expd), v > 0.5)
    assert np.all(np.diff(occ) < 0)  # more visible -> lower occlusion logit
    np.testing.assert_allclose(1 / (1 + np.exp(occ)), v, rtol=1e-5)


def test_contract_errors():
    tracker = ClassicalTracker()
    frame = np.zeros((64, 64, 3), np.uint8)
    with pytest.raises(RuntimeError, match="set_queries"):
        tracker.step(frame)
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        tracker.query_features(frame[None], np.zeros((4, 2)))
    with pytest.raises(ValueError, match="frame index"):
        tracker.query_features(frame[None], np.array([[3.0, 10.0, 10.0]]))
    features = tracker.query_features(frame[None], np.array([[0.0, 10.0, 10.0]]))
    other = ClassicalTracker(ClassicalTrackerConfig(context_keypoints=8))
    with pytest.raises(ValueError, match="recompute"):
        other.set_queries(features)
    with pytest.raises(ValueError, match="backend 'tapir'"):
        tracker.set_queries(QueryFeatures("tapir", "x", 1, {}))
    tracker.set_queries(features)
    with pytest.raises(ValueError, match="uint8"):
        tracker.step(frame.astype(np.float32))


def test_set_queries_resets_state(plane_video):
    v = plane_video
    q = _first_visible_queries(v)[:4]
    q[:, 0] = 0
    tracker = ClassicalTracker()
    features = tracker.query_features(v.frames, q)
    tracker.set_queries(features)
    for frame in v.frames[:8]:
        tracker.step(frame)
    tracker.set_queries(features)
    points, visibility = tracker.step(v.frames[0])
    # Back on the query frame after a reset: found again exactly where the queries are.
    assert np.all(visibility > 0.5)
    np.testing.assert_allclose(points, q[:, [2, 1]], atol=0.3)


def test_features_survive_a_msgpack_round_trip(plane_video):
    # Query features are stored in motion plans; decoded ones must track the same.
    import msgspec

    v = plane_video
    q = _first_visible_queries(v)[:6]
    q[:, 0] = 0
    tracker = ClassicalTracker()
    features = tracker.query_features(v.frames, q)
    blob = msgspec.msgpack.encode(features)
    decoded = msgspec.msgpack.decode(blob, type=QueryFeatures)
    # uint8 descriptors (18 KB) + float32 patches (26 KB) + small arrays; float descriptors: 100 KB.
    assert len(blob) < 60_000
    results = []
    for f in (features, decoded):
        tracker.set_queries(f)
        results.append([tracker.step(frame) for frame in v.frames[:4]])
    for (pa, va), (pb, vb) in zip(*results, strict=True):
        np.testing.assert_array_equal(pa, pb)
        np.testing.assert_array_equal(va, vb)


def test_track_video_starts_each_point_where_asked_in_both_directions():
    # Queries from a demo video, tracked through another recording of the same plane from a
    # start frame per point (the dense demo tracking of a plan): exact starts for the points of
    # this video's own queries, a search for the others.
    t_demo = 7
    demo, other, keep, q = _two_recordings(14, 5, 21, 0.85, 2.0, t_demo)
    tracker = ClassicalTracker()
    features = tracker.query_features(demo.frames, q)
    n = int(keep.sum())
    start = np.full(n, 6)
    tracks, vis = tracker.track_video(other.frames, features, start, np.zeros(n, bool))
    assert tracks.shape == (n, 14, 2) and vis.shape == (n, 14)
    gt, gt_occ = other.tracks[keep], other.occluded[keep]
    err = np.linalg.norm(tracks - gt, axis=-1)
    both = (vis > 0.5) & ~gt_occ
    assert both.sum() > 0.8 * (~gt_occ).sum()
    assert np.mean(err[both] < 2.0) > 0.9
    # Frames before the start were reached by the backward pass.
    assert both[:, :6].sum() > 0.8 * (~gt_occ[:, :6]).sum()
    # Exact starts in the query's own video: at the query frame the point is the query.
    own, own_vis = tracker.track_video(demo.frames, features, np.full(n, t_demo), np.ones(n, bool))
    np.testing.assert_allclose(own[:, t_demo], q[:, [2, 1]], atol=1e-4)
    assert (own_vis[:, t_demo] > 0.5).all()
    with pytest.raises(ValueError, match="start_frames"):
        tracker.track_video(demo.frames, features, np.zeros(n - 1, int), np.ones(n, bool))
