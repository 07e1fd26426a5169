"""The `tapir` tracker backend against the causal TAPIR reference fixture (online loop)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from robotap.tracking.protocol import QueryFeatures, Tracker

REPO = Path(__file__).resolve().parents[2]


def _specs() -> Path | None:
    env = os.environ.get("ROBOTAP_SPECS")
    for c in ([Path(env), Path(env) / "tapir"] if env else []) + [REPO.parent / "shared" / "specs" / "tapir"]:
        if (c / "fixture_causal_tapir.npz").is_file():
            return c
    return None


@pytest.fixture(scope="module")
def fixture() -> dict:
    d = _specs()
    if d is None:
        pytest.skip("TAPIR reference fixtures not found (../shared/specs/tapir or $ROBOTAP_SPECS)")
    return dict(np.load(d / "fixture_causal_tapir.npz"))


@pytest.fixture(scope="module")
def checkpoint_path(tmp_path_factory) -> Path:
    from robotap.algorithms.tapir import fixture_weights, parameters
    from robotap.algorithms.tapir.config import RELEASED_CHECKPOINTS
    from robotap.tracking import tapir_checkpoint as checkpoint

    path = tmp_path_factory.mktemp("ckpt") / "causal_tapir_checkpoint.npy"
    config = RELEASED_CHECKPOINTS[path.name]
    checkpoint.save_checkpoint(path, fixture_weights.recipe_params(parameters.parameter_shapes(config)))
    return path


@pytest.fixture(scope="module")
def tracker(checkpoint_path: Path):
    from robotap.tracking.tapir_backend import TapirTracker

    return TapirTracker.from_checkpoint(checkpoint_path)


def _run(tracker, frames) -> tuple[np.ndarray, np.ndarray]:
    out = [tracker.step(f) for f in frames]
    return np.stack([o[0] for o in out], axis=1), np.stack([o[1] for o in out], axis=1)


def test_online_tracking_matches_reference(tracker, fixture) -> None:
    from robotap.algorithms.tapir.visibility import visibility_score

    assert isinstance(tracker, Tracker)
    assert tracker.fingerprint().startswith("tapir:causal_tapir:")
    video, queries = fixture["video"], fixture["query_points"]
    feats = tracker.query_features(video, queries)
    assert feats.count == 8 and feats.backend == "tapir"
    # Round trip through msgspec, as in a stored plan.
    import msgspec

    feats = msgspec.msgpack.decode(msgspec.msgpack.encode(feats), type=QueryFeatures)
    tracker.set_queries(feats)
    assert tracker.bucket == 32
    tracks, vis = _run(tracker, video)
    np.testing.assert_allclose(tracks, fixture["online_tracks"][0], atol=2e-3)
    expected_vis = np.asarray(visibility_score(fixture["online_occlusion"][0], fixture["online_expected_dist"][0]))
    np.testing.assert_allclose(vis, expected_vis, atol=1e-4)
    assert tracks.dtype == np.float32 and vis.dtype == np.float32


def test_other_frame_sizes_map_back_to_input_pixels(tracker, fixture) -> None:
    # Nearest-neighbour x2 rows, x3 columns: the area filter brings back the exact 256 frame,
    # so tracks must be the reference's, scaled by (3, 2) in (x, y).
    video = np.repeat(np.repeat(fixture["video"], 2, axis=1), 3, axis=2)
    queries = fixture["query_points"] * np.array([1.0, 2.0, 3.0], np.float32)
    tracker.set_queries(tracker.query_features(video, queries))
    tracks, _ = _run(tracker, video)
    np.testing.assert_allclose(tracks, fixture["online_tracks"][0] * np.array([3.0, 2.0]), atol=6e-3)


def test_switching_sets_within_a_bucket_does_not_recompile(tracker, fixture) -> None:
    from robotap.tracking import tapir_backend

    video = fixture["video"]
    feats = tracker.query_features(video, fixture["query_points"])
    tracker.set_queries(feats)
    tracker.step(video[0])
    compiled = tapir_backend._jit_step._cache_size()
    more = tracker.query_features(video, np.concatenate([fixture["query_points"]] * 3)[:20])
    tracker.set_queries(more)
    pts, vis = tracker.step(video[0])
    assert pts.shape == (20, 2) and vis.shape == (20,)
    assert tapir_backend._jit_step._cache_size() == compiled
    # The first 8 of the 20 are the same queries from a zero state: same answer as before.
    tracker.set_queries(feats)
    first, _ = tracker.step(video[0])
    np.testing.assert_allclose(pts[:8], first, atol=1e-4)


def test_replacing_a_query_resets_only_its_state(checkpoint_path, fixture) -> None:
    from robotap.tracking.tapir_backend import TapirTracker

    a = TapirTracker.from_checkpoint(checkpoint_path)
    video = fixture["video"]
    feats = a.query_features(video, fixture["query_points"])
    a.set_queries(feats)
    ref_tracks, _ = _run(a, video)

    # Same point, new state from frame 3 on: equals a fresh tracker started at frame 3.
    a.set_queries(feats)
    _run(a, video[:3])
    one = a.query_features(video, fixture["query_points"][3:4])
    a.replace_queries([3], one)
    tail, _ = _run(a, video[3:])
    a.set_queries(feats)
    fresh, _ = _run(a, video[3:])
    others = [i for i in range(8) if i != 3]
    np.testing.assert_allclose(tail[others], ref_tracks[others, 3:], atol=1e-4)
    np.testing.assert_allclose(tail[3], fresh[3], atol=1e-4)
    # The reset is visible: with its history the point is elsewhere than without it.
    assert np.abs(ref_tracks[3, 3:] - fresh[3]).max() > 1e-2


def test_bad_inputs_are_refused(tracker, fixture) -> None:
    feats = tracker.query_features(fixture["video"], fixture["query_points"])
    foreign = QueryFeatures("tapir", "tapir:causal_tapir:" + "0" * 64, feats.count, feats.arrays)
    with pytest.raises(ValueError, match="were made with"):
        tracker.set_queries(foreign)
    with pytest.raises(ValueError, match="backend 'classical'"):
        tracker.set_queries(QueryFeatures("classical", feats.fingerprint, feats.count, feats.arrays))
    with pytest.raises(ValueError, match="exceed the largest bucket 256"):
        tracker.query_features(fixture["video"][:1], np.zeros((257, 3), np.float32))
    with pytest.raises(ValueError, match="frame indices"):
        tracker.query_features(fixture["video"], np.array([[6.0, 1.0, 1.0]], np.float32))
    with pytest.raises(ValueError, match="uint8"):
        tracker.step(np.zeros((256, 256, 3), np.float32))


def test_bfloat16_mode_stays_close_to_float32(checkpoint_path, fixture) -> None:
    from robotap.tracking.tapir_backend import TapirTracker, TapirTrackerConfig

    bf = TapirTracker.from_checkpoint(checkpoint_path, config=TapirTrackerConfig(buckets=(8,), precision="bfloat16"))
    bf.set_queries(bf.query_features(fixture["video"], fixture["query_points"]))
    tracks, _ = _run(bf, fixture["video"])
    dev = np.abs(tracks - fixture["online_tracks"][0])
    assert dev.max() < 0.5  # px; bf16 operands in the mixer's matmuls only
    assert dev.max() > 1e-5  # and it really ran in reduced precision
