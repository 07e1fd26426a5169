"""TAPIR / BootsTAPIR against the reference fixtures (SPEC §18), front of the pipeline first.

Weights: the SPEC §16 recipe, written as an official `.npy` and read back through the loader.
Tolerances: SPEC §18.3 (about 10x the float noise between implementations).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robotap.algorithms.tapir import backbone
from robotap.algorithms.tapir.layers import l2_normalize, preprocess_frames
from robotap.algorithms.tapir.visibility import is_visible

TRACK_ATOL = 2e-3  # px
LOGIT_ATOL = 5e-4
RAW_ATOL = 2e-4
GRID_ATOL = 1e-5
STATE_ATOL = 1e-3

CAUSAL = ["causal_tapir", pytest.param("causal_bootstapir", marks=pytest.mark.slow)]
ALL = [
    "causal_tapir",
    pytest.param("causal_bootstapir", marks=pytest.mark.slow),
    pytest.param("tapir_offline", marks=pytest.mark.slow),
    pytest.param("bootstapir_offline", marks=pytest.mark.slow),
]


def close(actual, expected, atol: float, what: str) -> None:
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape, (what, actual.shape, expected.shape)
    np.testing.assert_allclose(actual, expected, rtol=0, atol=atol, err_msg=what)


@pytest.fixture(scope="module")
def frame0_features():
    cache = {}

    def get(case):
        if case.name not in cache:

            @jax.jit
            def run(params, frame):
                x = preprocess_frames(frame[None])
                out = backbone.resnet(params["resnet"], x)
                lowres = out.units[3]
                extra = backbone.extra_convs(params["extra_convs"], lowres) if params["extra_convs"] else lowres
                grid = backbone.feature_grid(params, x)
                return out, extra, grid

            cache[case.name] = run(case.params, jnp.asarray(case.fixture["video"][0]))
        return cache[case.name]

    return get


@pytest.mark.parametrize("name", CAUSAL)
def test_backbone_intermediates(model_case, frame0_features, name: str) -> None:
    case = model_case(name)
    f = case.fixture
    out, extra, grid = frame0_features(case)
    stem = out.initial_conv[0]
    # Both corners: symmetric padding of the stride-2 7x7 conv passes the top-left, fails the other.
    close(stem[:8, :8], f["frame0_initial_conv_topleft8"], 1e-5, "initial conv top-left")
    close(stem[-8:, -8:], f["frame0_initial_conv_bottomright8"], 1e-5, "initial conv bottom-right")
    unit0 = out.units[0][0]
    close(unit0[:8, :8], f["frame0_resnet_unit_0_topleft8"], RAW_ATOL, "unit 0 top-left")
    close(unit0[-8:, -8:], f["frame0_resnet_unit_0_bottomright8"], RAW_ATOL, "unit 0 bottom-right")
    close(out.units[1][0, ..., :16], f["frame0_resnet_unit_1_ch0to15"], RAW_ATOL, "unit 1")
    close(out.units[2][0, ..., :16], f["frame0_resnet_unit_2_ch0to15"], RAW_ATOL, "unit 2")
    close(out.units[3][0, ..., :32], f["frame0_resnet_unit_3_ch0to31"], RAW_ATOL, "unit 3")
    close(jnp.linalg.norm(out.units[1][0], axis=-1), f["frame0_resnet_unit_1_l2norm"], 1e-3, "unit 1 norm")
    close(jnp.linalg.norm(out.units[3][0], axis=-1), f["frame0_resnet_unit_3_l2norm"], 1e-3, "unit 3 norm")
    if case.config.extra_convs:
        close(extra[0, ..., :32], f["frame0_extra_convs_out_ch0to31"], RAW_ATOL, "extra convs")
        close(jnp.linalg.norm(extra[0], axis=-1), f["frame0_extra_convs_out_l2norm"], 1e-3, "extra convs norm")
    close(grid.lowres[0], f["frame0_lowres"], GRID_ATOL, "lowres grid")
    close(grid.hires[0, ..., :32], f["frame0_hires_ch0to31"], GRID_ATOL, "hires grid")
    np.testing.assert_allclose(np.linalg.norm(np.asarray(grid.lowres[0]), axis=-1), 1.0, atol=1e-5)
    assert np.asarray(l2_normalize(jnp.zeros((2, 4)))).max() == 0.0  # the 1e-12 floor, no NaN


@pytest.mark.parametrize("name", ALL)
def test_offline_pass_every_iteration(model_case, name: str) -> None:
    case = model_case(name)
    f = case.fixture
    out = case.offline()
    close(out.query_features[0].lowres, f["query_feats_lowres"][0], GRID_ATOL, "query lowres")
    close(out.query_features[0].hires, f["query_feats_hires"][0], GRID_ATOL, "query hires")
    if "init_cost_volume" in f:
        close(out.initial_cost_volume, f["init_cost_volume"][0], 1e-5, "cost volume")
    close(out.initial_heatmap_logits, f["init_heatmap_logits"][0], 2e-3, "heatmap logits")
    close(out.mixer_inputs[0], f["offline_mixer_input_iter0"], 5e-4, "mixer input 0")
    close(out.mixer_inputs[1], f["offline_mixer_input_iter1"], 5e-4, "mixer input 1")
    assert out.mixer_inputs.shape[-1] == case.config.mixer_input_dim
    for i, it in enumerate(out.iterates):
        close(it.positions, f["offline_iters_tracks"][i, 0], TRACK_ATOL, f"tracks iter {i}")
        close(it.occlusion, f["offline_iters_occlusion"][i, 0], LOGIT_ATOL, f"occlusion iter {i}")
        close(it.expected_dist, f["offline_iters_expected_dist"][i, 0], LOGIT_ATOL, f"expected_dist iter {i}")
    close(out.tracks, f["offline_tracks"][0], TRACK_ATOL, "tracks")
    close(out.occlusion, f["offline_occlusion"][0], LOGIT_ATOL, "occlusion")
    close(out.expected_dist, f["offline_expected_dist"][0], LOGIT_ATOL, "expected_dist")
    assert np.array_equal(np.asarray(is_visible(out.occlusion, out.expected_dist)), f["offline_visible"][0])
    # The query constraint: each track passes through its own query at the query frame.
    q = f["query_points"]
    t = q[:, 0].astype(int)
    close(np.asarray(out.iterates[0].positions)[np.arange(len(q)), t], q[:, [2, 1]], 1e-4, "constraint")


@pytest.mark.parametrize("name", ALL)
def test_offline_without_query_constraint(model_case, name: str) -> None:
    case = model_case(name)
    f = case.fixture
    out = case.offline(query_constraint=False)
    for i, it in enumerate(out.iterates):
        close(it.positions, f["offline_unconstrained_iters_tracks"][i, 0], TRACK_ATOL, f"tracks iter {i}")
        close(it.occlusion, f["offline_unconstrained_iters_occlusion"][i, 0], LOGIT_ATOL, f"occ iter {i}")
        close(it.expected_dist, f["offline_unconstrained_iters_expected_dist"][i, 0], LOGIT_ATOL, f"expd iter {i}")


@pytest.mark.parametrize("name", CAUSAL)
def test_online_loop_and_causal_state(model_case, name: str) -> None:
    case = model_case(name)
    f = case.fixture
    query, steps, states = case.online()
    close(query.lowres, f["query_feats_lowres"][0], GRID_ATOL, "query lowres")
    close(query.hires, f["query_feats_hires"][0], GRID_ATOL, "query hires")
    tracks = np.stack([np.asarray(s.tracks) for s in steps], axis=1)
    occ = np.stack([np.asarray(s.occlusion) for s in steps], axis=1)
    expd = np.stack([np.asarray(s.expected_dist) for s in steps], axis=1)
    close(tracks, f["online_tracks"][0], TRACK_ATOL, "online tracks")
    close(occ, f["online_occlusion"][0], LOGIT_ATOL, "online occlusion")
    close(expd, f["online_expected_dist"][0], LOGIT_ATOL, "online expected_dist")
    assert np.array_equal(np.asarray(is_visible(occ, expd)), f["online_visible"][0])
    for i in range(len(steps[0].iterates)):
        it_tracks = np.concatenate([np.asarray(s.iterates[i].positions) for s in steps], axis=1)
        it_occ = np.concatenate([np.asarray(s.iterates[i].occlusion) for s in steps], axis=1)
        it_expd = np.concatenate([np.asarray(s.iterates[i].expected_dist) for s in steps], axis=1)
        close(it_tracks, f["online_iters_tracks"][i, 0], TRACK_ATOL, f"online tracks iter {i}")
        close(it_occ, f["online_iters_occlusion"][i, 0], LOGIT_ATOL, f"online occ iter {i}")
        close(it_expd, f["online_iters_expected_dist"][i, 0], LOGIT_ATOL, f"online expd iter {i}")
    assert len(states[0]) == int(f["causal_state_num_entries"])
    assert sorted(k.rsplit("/", 1)[-1] for k in states[0][0]) == sorted(
        k.rsplit("/", 1)[-1] for k in f["causal_state_keys"]
    )
    for when, state in (("after_frame0", states[0]), ("after_last", states[1])):
        for it in (0, 3):
            for blk in ("block", "block_11"):
                for conv in (1, 2):
                    key = f"causal_state_{when}_iter{it}_{blk}_causal_{conv}"
                    close(state[it][f"tapir/~/pips_mlp_mixer/{blk}_causal_{conv}"], f[key], STATE_ATOL, key)
    # Online from a zero state equals the offline causal pass without the query constraint.
    offline = case.offline(query_constraint=False)
    close(tracks, offline.tracks, 1e-3, "online vs offline unconstrained")


@pytest.mark.slow
def test_track_video_chunks_queries_without_changing_results(model_case) -> None:
    from robotap.algorithms.tapir import model

    case = model_case("causal_tapir")
    f = case.fixture
    out = model.track_video(case.params, case.config, f["video"], f["query_points"], query_chunk_size=3)
    close(out.tracks, f["offline_tracks"][0], TRACK_ATOL, "chunked tracks")
    close(out.occlusion, f["offline_occlusion"][0], LOGIT_ATOL, "chunked occlusion")
    close(out.expected_dist, f["offline_expected_dist"][0], LOGIT_ATOL, "chunked expected_dist")
    with pytest.raises(ValueError, match="query_chunk_size"):
        model.track_video(case.params, case.config, f["video"], f["query_points"], query_chunk_size=0)


@pytest.mark.slow
def test_larger_input_runs_two_resolutions(model_case) -> None:
    """264x264 -> resolutions [256, 264]: 8 refinement iterations, tracks in input pixels.

    No reference exists for this path (SPEC §11 was read, not run); this pins the schedule:
    9 list entries, the answer is the mean of entries 4 and 8, and scaling up the input (by
    nearest-neighbour padding of 4 px each side) keeps tracks near the 256 answer + 4 px.
    """
    import jax.numpy as jnp

    from robotap.algorithms.tapir import model

    case = model_case("causal_tapir")
    f = case.fixture
    video = np.pad(f["video"], ((0, 0), (4, 4), (4, 4), (0, 0)), mode="edge")
    queries = f["query_points"] + np.array([0.0, 4.0, 4.0], np.float32)
    out = model.jit_track_offline(case.params, case.config, jnp.asarray(video), jnp.asarray(queries))
    assert len(out.iterates) == 9
    mean = (np.asarray(out.iterates[4].positions) + np.asarray(out.iterates[8].positions)) / 2
    close(out.tracks, mean, 1e-4, "mean of resolutions")
    tracks = np.asarray(out.tracks)
    assert np.all(np.isfinite(tracks))
    # The query constraint holds in input pixels.
    t = f["query_points"][:, 0].astype(int)
    close(np.asarray(out.iterates[0].positions)[np.arange(8), t], queries[:, [2, 1]], 1e-3, "constraint")
    # Query 4 sits on the moving square, which the 256 pass follows well: still found.
    ref = f["offline_tracks"][0][4] + 4.0
    assert np.abs(tracks[4] - ref).max() < 8.0
