"""Dense demo tracking over worker processes: the same arrays as in one process."""

import pickle

import numpy as np

from robotap.demo_format import Demo, make_metadata
from robotap.planning.dense_tracking import DenseTrackingParams, track_demos
from robotap.tracking.classical import ClassicalTracker, ClassicalTrackerConfig
from robotap.tracking.video_io import plane_texture, synthetic_plane_video


def plane_demos(count: int, frames: int = 12) -> list[Demo]:
    """Recordings of one textured plane, each with its own motion."""
    texture = plane_texture(384, np.random.default_rng(4))
    demos = []
    for k in range(count):
        video = synthetic_plane_video(frames, 160, 160, 8, seed=30 + k, texture=texture,
                                      occluder=False, motion=1.0 + 0.25 * k)
        t = np.arange(frames)
        meta = make_metadata("synthetic", 10.0, t * 100_000_000, np.zeros((frames, 7)),
                             np.zeros((frames, 6)), np.ones(frames), np.ones(frames) * 0.085,
                             np.zeros((frames, 6)))
        demos.append(Demo(meta, video.frames))
    return demos


def test_a_classical_tracker_travels_as_its_config():
    tracker = ClassicalTracker(ClassicalTrackerConfig(sift_max_features=500))
    copy = pickle.loads(pickle.dumps(tracker))
    assert copy.config == tracker.config and copy.fingerprint() == tracker.fingerprint()


def test_demos_tracked_in_worker_processes_give_the_same_tracks():
    demos = plane_demos(3)
    params = DenseTrackingParams(points=96, query_frames=2, margin_px=16)
    seen: list[str] = []
    one = track_demos(demos, ClassicalTracker(), params)
    two = track_demos(demos, ClassicalTracker(), params, workers=2,
                      progress=lambda done, total, label: seen.append(label))
    assert sorted(seen) == ["demo 0", "demo 1", "demo 2"]
    assert np.array_equal(one.queries, two.queries)
    for a, b in zip(one.tracks + one.visible, two.tracks + two.visible, strict=True):
        assert np.array_equal(a, b)
    assert any((v > 0.5).mean() > 0.5 for v in one.visible)  # it tracked something


def test_each_tracking_worker_runs_opencv_on_one_thread():
    import cv2

    from robotap.planning.dense_tracking import _prepare_worker

    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(2)
        _prepare_worker(ClassicalTracker())  # what each worker process runs first
        assert cv2.getNumThreads() == 1
        _prepare_worker(object())  # a tracker without the hook is left alone
    finally:
        cv2.setNumThreads(before)


def test_a_second_tracking_of_the_demos_reads_the_first_ones_keypoints(tmp_path):
    # The plan builder's extra points go through the demos a second time: with a cache
    # directory, the first pass's SIFT keypoints are kept per demo and the second pass (in
    # worker processes) gives the tracks it gives without them.
    demos = plane_demos(2)
    first = DenseTrackingParams(points=64, query_frames=2, margin_px=16, seed=1)
    extra = DenseTrackingParams(points=48, query_frames=2, margin_px=16, seed=2)
    without = track_demos(demos, ClassicalTracker(), extra)
    track_demos(demos, ClassicalTracker(), first, cache_dir=tmp_path, workers=2)
    kept = sorted((tmp_path / "keypoints").glob("*.npz"))
    assert len(kept) == 2  # one file per demo
    again = track_demos(demos, ClassicalTracker(), extra, cache_dir=tmp_path, workers=2)
    for a, b in zip(without.tracks + without.visible, again.tracks + again.visible, strict=True):
        assert np.array_equal(a, b)
    # Another tracker setting is another detector: its keypoints are not these.
    track_demos(demos, ClassicalTracker(ClassicalTrackerConfig(sift_max_features=500)), extra,
                cache_dir=tmp_path)
    assert len(list((tmp_path / "keypoints").glob("*.npz"))) == 4
