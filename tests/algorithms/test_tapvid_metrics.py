"""TAP-Vid metrics against the reference numbers in fixture_metrics.npz (SPEC §19)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from robotap.algorithms.tapvid_metrics import (
    METRIC_NAMES,
    compute_tapvid_metrics,
    evaluated_frames,
    rescale_tracks,
    visibility_score,
    visible_from_logits,
)

FIXTURE = Path("/work/shared/specs/tapir/fixture_metrics.npz")
if not FIXTURE.exists():
    FIXTURE = Path(__file__).resolve().parents[3] / "shared/specs/tapir/fixture_metrics.npz"


@pytest.fixture(scope="module")
def fixture() -> dict[str, np.ndarray]:
    if not FIXTURE.exists():
        pytest.skip(f"{FIXTURE} not present")
    with np.load(FIXTURE) as f:
        return {k: f[k] for k in f.files}


@pytest.mark.parametrize("mode", ["first", "strided"])
@pytest.mark.parametrize("reduction", ["video", "track"])
def test_metrics_match_reference(fixture, mode, reduction):
    got = compute_tapvid_metrics(
        fixture[f"{mode}_query_points"],
        fixture[f"{mode}_gt_occluded"],
        fixture[f"{mode}_gt_tracks"],
        fixture[f"{mode}_pred_occluded"],
        fixture[f"{mode}_pred_tracks"],
        query_mode=mode,
        trackwise=reduction == "track",
    )
    assert set(got) == set(METRIC_NAMES)
    for name in METRIC_NAMES:
        want = fixture[f"{mode}_{reduction}_{name}"]
        assert got[name].shape == want.shape, name
        np.testing.assert_allclose(got[name], want, rtol=0, atol=1e-12, err_msg=name)


def test_query_modes_differ_on_the_same_inputs(fixture):
    # The two protocols count different frames, so the 'strided' inputs scored as 'first'
    # must give different numbers (catches a mode switch that is silently ignored).
    args = [fixture[f"strided_{k}"] for k in ("query_points", "gt_occluded", "gt_tracks",
                                                "pred_occluded", "pred_tracks")]
    first = compute_tapvid_metrics(*args, query_mode="first")
    strided = compute_tapvid_metrics(*args, query_mode="strided")
    assert not np.allclose(first["average_jaccard"], strided["average_jaccard"])


def test_evaluated_frames_first_and_strided():
    q = np.array([[[2.4, 0, 0], [0.0, 0, 0]]])
    first = evaluated_frames(q, 5, "first")
    strided = evaluated_frames(q, 5, "strided")
    np.testing.assert_array_equal(first[0, 0], [0, 0, 0, 1, 1])
    np.testing.assert_array_equal(first[0, 1], [0, 1, 1, 1, 1])
    np.testing.assert_array_equal(strided[0, 0], [1, 1, 0, 1, 1])
    with pytest.raises(ValueError, match="query_mode"):
        evaluated_frames(q, 5, "last")


def test_hand_computed_case():
    # One video, one track, 5 frames, query at frame 0 -> frames 1..4 count ('first').
    q = np.zeros((1, 1, 3))
    gt = np.zeros((1, 1, 5, 2))
    gt_occ = np.array([[[False, False, False, True, False]]])
    pred = gt.copy()
    pred[0, 0, :, 0] = [0.0, 0.5, 3.0, 0.0, 20.0]  # errors 0.5, 3, (occluded), 20 on eval frames
    pred_occ = np.array([[[False, False, False, False, True]]])
    m = compute_tapvid_metrics(q, gt_occ, gt, pred_occ, pred, query_mode="first")
    assert m["occlusion_accuracy"][0] == pytest.approx(2 / 4)
    # Visible eval frames: 1 (0.5 px), 2 (3 px), 4 (20 px).
    assert m["pts_within_1"][0] == pytest.approx(1 / 3)
    assert m["pts_within_4"][0] == pytest.approx(2 / 3)
    assert m["pts_within_16"][0] == pytest.approx(2 / 3)
    # delta=1: TP = frame 1; FP = frame 2 (too far) + frame 3 (gt occluded) -> 1 / (3 + 2).
    assert m["jaccard_1"][0] == pytest.approx(1 / 5)
    # delta=4: TP = frames 1, 2; FP = frame 3 -> 2 / (3 + 1).
    assert m["jaccard_4"][0] == pytest.approx(2 / 4)
    assert m["average_jaccard"][0] == pytest.approx(np.mean([m[f"jaccard_{d}"][0] for d in (1, 2, 4, 8, 16)]))


def test_shape_mismatch_is_named():
    z = np.zeros((1, 2, 4), dtype=bool)
    with pytest.raises(ValueError, match="pred_tracks"):
        compute_tapvid_metrics(np.zeros((1, 2, 3)), z, np.zeros((1, 2, 4, 2)), z,
                               np.zeros((1, 2, 5, 2)), "first")


def test_visibility_postprocessing_matches_reference(fixture):
    occ = fixture["postprocess_occlusion_logits"]
    expd = fixture["postprocess_expected_dist_logits"]
    np.testing.assert_array_equal(visible_from_logits(occ, expd), fixture["postprocess_visible"])
    assert visibility_score(np.float32(0.0), np.float32(0.0)) == pytest.approx(0.25)
    # Large logits must not round the score to exactly 0 or NaN.
    assert 0.0 < visibility_score(np.array([50.0]), np.array([0.0]))[0] < 1e-20


def test_rescale_tracks_is_a_pure_scale():
    xy = np.array([[[10.0, 20.0]]])
    np.testing.assert_allclose(rescale_tracks(xy, (480, 640)), [[[4.0, 20 * 256 / 480]]])
