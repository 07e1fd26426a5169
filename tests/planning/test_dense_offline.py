"""`planning.dense.mode = "offline"`: demos tracked with TAPIR's offline model, each demo
whole, the points queried elsewhere tracked from their query features (cross-video)."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from robotap.demo_format import Demo, make_metadata
from robotap.planning.dense_tracking import DenseTrackingParams, _cache_key, track_demos
from robotap.tracking.video_io import synthetic_plane_video

OFFLINE = DenseTrackingParams(mode="offline")
# Demo 0 at 256x256 (the model's size, so its own tracker runs on the same pixels); one
# point on a later frame, one near a border.
QUERIES = np.array([[0, 0, 64.0, 64.0], [0, 0, 128.5, 190.25], [0, 3, 100.0, 100.0],
                    [0, 5, 200.7, 30.2], [0, 2, 17.3, 230.9]])


def plane_demo(frames: int = 6, seed: int = 30) -> Demo:
    video = synthetic_plane_video(frames, 256, 256, 8, seed=seed, occluder=False)
    t = np.arange(frames)
    meta = make_metadata("synthetic", 10.0, t * 100_000_000, np.zeros((frames, 7)),
                         np.zeros((frames, 6)), np.ones(frames), np.ones(frames) * 0.085,
                         np.zeros((frames, 6)))
    return Demo(meta, video.frames)


@pytest.fixture(scope="module")
def tapir(tmp_path_factory):
    """Offline TAPIR over the SPEC §16 recipe weights, in the official checkpoint format."""
    from robotap.algorithms.tapir import fixture_weights, parameters
    from robotap.algorithms.tapir.config import RELEASED_CHECKPOINTS
    from robotap.tracking import tapir_checkpoint as checkpoint
    from robotap.tracking.tapir_backend import TapirTracker

    name = "tapir_checkpoint_panning.npy"
    path = tmp_path_factory.mktemp("tapir") / name
    shapes = parameters.parameter_shapes(RELEASED_CHECKPOINTS[name])
    checkpoint.save_checkpoint(path, fixture_weights.recipe_params(shapes))
    return TapirTracker.from_checkpoint(path, isolate=False)


def test_offline_dense_tracking_is_the_offline_model_on_each_demo(tapir, tmp_path):
    from robotap.algorithms.tapir import model
    from robotap.algorithms.tapir.visibility import visibility_score

    # Demo 1 is a copy of demo 0: there the points are cross-video queries, tracked from
    # demo 0's features without the query constraint, which must be the unconstrained
    # offline model on that same clip; in demo 0 they are its own, constrained.
    demo = plane_demo()
    demos = [demo, Demo(demo.metadata, demo.frames.copy())]
    seen: list[str] = []
    dense = track_demos(demos, tapir, OFFLINE, cache_dir=tmp_path, queries=QUERIES,
                        progress=lambda done, total, label: seen.append(label))
    assert seen == ["demo 0 (offline)", "demo 1 (offline)"]
    queries = QUERIES[:, 1:4].astype(np.float32)
    tracks, occ, expd = tapir.track_offline(demo.frames, queries, query_chunk_size=len(queries))
    np.testing.assert_allclose(dense.tracks[0], tracks, rtol=0, atol=1e-3)
    np.testing.assert_allclose(dense.visible[0], visibility_score(occ, expd), rtol=0, atol=1e-4)
    free = model.track_video(tapir._params, tapir._model_config, demo.frames, queries,
                             query_chunk_size=len(queries), query_constraint=False)
    np.testing.assert_allclose(dense.tracks[1], free.tracks, rtol=0, atol=1e-3)
    np.testing.assert_allclose(dense.visible[1], visibility_score(free.occlusion, free.expected_dist),
                               rtol=0, atol=1e-4)
    # The constraint (on the initial estimate, which refinement then moves) shows: the same
    # frames give other tracks for own points than for cross-video ones.
    assert np.abs(dense.tracks[1] - dense.tracks[0]).max() > 0.1
    # A second build reads the cache, made under the offline key (one entry per demo,
    # although their frames are the same: the own points differ).
    assert len(list(tmp_path.glob("*.npz"))) == 2
    again = track_demos(demos, tapir, OFFLINE, cache_dir=tmp_path, queries=QUERIES)
    assert all(np.array_equal(a, b) for a, b in zip(again.tracks, dense.tracks, strict=True))


def test_offline_mode_needs_a_tracker_with_an_offline_model():
    from robotap.tracking.classical import ClassicalTracker

    with pytest.raises(ValueError, match=r"planning\.dense\.mode = 'offline'.*'classical'"):
        track_demos([plane_demo(frames=3)], ClassicalTracker(), OFFLINE, queries=QUERIES[:2])
    with pytest.raises(msgspec.ValidationError, match=r"\$\.mode"):
        msgspec.convert({"mode": "batch"}, DenseTrackingParams)


def test_the_mode_changes_the_cache_key_and_the_plan_settings_only_when_offline():
    from robotap.planning.build import planning_settings
    from robotap.planning.config import PlanningSection

    demo = plane_demo(frames=3)
    own = QUERIES[:, 0] == 0
    online = _cache_key(demo, "fp", QUERIES)
    assert _cache_key(demo, "fp", QUERIES, None, own) not in (online, _cache_key(demo, "fp", QUERIES, None, ~own))
    # Online, the recorded settings are those of before the setting existed (their sha256
    # is pinned in test_build.py); offline is recorded, so a plan built online is stale.
    assert "mode" not in planning_settings(PlanningSection())["dense"]
    assert planning_settings(PlanningSection(dense=OFFLINE))["dense"]["mode"] == "offline"
