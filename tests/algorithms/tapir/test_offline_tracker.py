"""`TapirTracker.track_offline`: the tracker's own path (checks, scaling to the clip's size,
query chunks) over the reference's offline fixture, for the offline checkpoints, and the
offline model refused frame by frame with the reason."""

from __future__ import annotations

import numpy as np
import pytest

TRACK_ATOL = 1e-3  # px, the brief's bound against the reference fixtures


@pytest.mark.parametrize("name", ["tapir_offline", "bootstapir_offline"])
def test_the_tracker_tracks_a_clip_offline_as_the_reference_does(model_case, name):
    from robotap.tracking.tapir_backend import TapirTracker

    case = model_case(name)
    f = case.fixture
    tracker = TapirTracker.from_checkpoint(case.path, isolate=False)
    # Chunks of 3 for 8 queries: the padded last chunk must not change a point.
    tracks, occlusion, expected_dist = tracker.track_offline(
        f["video"], f["query_points"], query_chunk_size=3)
    np.testing.assert_allclose(tracks, f["offline_tracks"][0], rtol=0, atol=TRACK_ATOL)
    np.testing.assert_allclose(occlusion, f["offline_occlusion"][0], rtol=0, atol=1e-3)
    np.testing.assert_allclose(expected_dist, f["offline_expected_dist"][0], rtol=0, atol=1e-3)
    assert tracks.dtype == np.float32 and tracks.shape == (8, f["video"].shape[0], 2)


def test_a_clip_not_a_multiple_of_8_runs_resized_and_answers_in_its_own_pixels(
        model_case, monkeypatch):
    # The model needs multiples of 8: a 261x262 clip runs at 256x256, queries scaled in and
    # tracks scaled back. A stand-in model answers each query's own place on every frame.
    from robotap.algorithms.tapir import model
    from robotap.tracking.tapir_backend import TapirTracker

    seen = {}

    def echo(params, config, video, query_points, query_chunk_size=64):
        seen["video"] = video.shape
        xy = np.asarray(query_points)[:, [2, 1]]
        t = video.shape[0]
        return model.VideoTracks(np.repeat(xy[:, None], t, 1), np.zeros((len(xy), t)),
                                 np.zeros((len(xy), t)))

    monkeypatch.setattr(model, "track_video", echo)
    tracker = TapirTracker.from_checkpoint(model_case("tapir_offline").path, isolate=False)
    frames = np.zeros((3, 261, 262, 3), np.uint8)
    queries = np.array([[0, 100.0, 50.0], [2, 260.5, 261.5]], np.float32)
    tracks, _, _ = tracker.track_offline(frames, queries)
    assert seen["video"] == (3, 256, 256, 3)
    np.testing.assert_allclose(tracks[:, 1], queries[:, [2, 1]], atol=1e-4)


def test_the_offline_model_refuses_frame_by_frame_with_the_reason(model_case):
    from robotap.tracking.tapir_backend import TapirTracker

    case = model_case("tapir_offline")
    tracker = TapirTracker.from_checkpoint(case.path, isolate=False)
    features = tracker.query_features(case.fixture["video"], case.fixture["query_points"])
    with pytest.raises(ValueError, match="whole clips only"):
        tracker.set_queries(features)
    with pytest.raises(ValueError, match=r"queries must be \[N, 3\]"):
        tracker.track_offline(case.fixture["video"], np.zeros((2, 2), np.float32))


def test_robotap_track_runs_an_offline_checkpoint_offline(model_case, tmp_path):
    # Once refused ("backend 'tapir' has no offline mode"): the command, its checkpoint
    # loading (in an isolated child) and its output file, against the reference fixture.
    from robotap.cli import track as track_cli

    case = model_case("tapir_offline")
    np.save(tmp_path / "clip.npy", case.fixture["video"])
    np.save(tmp_path / "queries.npy", case.fixture["query_points"])
    out = tmp_path / "tracks.npz"
    assert track_cli.main(["--checkpoint", str(case.path), "--video", str(tmp_path / "clip.npy"),
                           "--queries", str(tmp_path / "queries.npy"), "--mode", "offline",
                           "--out", str(out)]) == 0
    with np.load(out) as got:
        np.testing.assert_allclose(got["tracks"], case.fixture["offline_tracks"][0], rtol=0,
                                   atol=TRACK_ATOL)
