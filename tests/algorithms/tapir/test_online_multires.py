"""Online (causal) TAPIR above 256x256 (SPEC §11 online: the initial estimate at 256, then the
refinement iterations at each refinement resolution in turn, each with its own query features
and causal state) against the official implementation, through `TapirTracker` with
`TapirTrackerConfig.resolution`.

The fixture `fixtures/fixture_online_multires.npz` was made with the official haiku code
(google-deepmind/tapnet, the copy the side-by-side benchmark uses; jax/jaxlib 0.10.2 CPU,
dm-haiku 0.0.17, float32) through `benchmarks/_tapnet_worker.py`, the harness of
`robotap-bench tracker --reference-tapnet`, which builds the model as the official causal live
demo does (`ParameterizedTAPIR`, `tapir_kwargs` per variant as in
`benchmarks/tracker.py:REFERENCE_KWARGS`, `query_chunk_size=64`, one jitted predict per frame
with the causal context carried, the prediction the last iterate `v[-1]`):

- weights: the SPEC §16 recipe (`fixture_weights.recipe_params`) written as
  `causal_tapir_checkpoint.npy` / `causal_bootstapir_checkpoint.npy`;
- video: `fixture_offline_multires.npz`'s clip (6, 264, 520) (its docstring has the recipe),
  for which the model picks 3 refinement resolutions (256x256, 256x360, 264x520): 12
  iterations, 3 causal states, another aspect ratio in the middle;
- queries `query_points`: that fixture's five frame-0 queries (nudged there so that no
  initial heatmap argmax can flip between implementations), features from frame 0;
- `<model>_{tracks, occlusion, expected_dist}`: [5, 6, 2] px of the clip, [5, 6] logits,
  from a fresh causal state over the 6 frames.

Measured (2 cores): ours vs official, tracks <= 1.7e-4 px, occlusion <= 5.8e-5, expected_dist
<= 4.9e-5 for both models.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

FIXTURES = Path(__file__).parent / "fixtures"
TRACK_ATOL = 1e-3  # px, the project's bound against the reference
LOGIT_ATOL = 1e-3


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    with np.load(FIXTURES / "fixture_online_multires.npz") as z:
        out = dict(z)
    with np.load(FIXTURES / "fixture_offline_multires.npz") as z:
        out["video"] = z["video"]
    return out


def recipe_tracker(variant: str, folder: Path, resolution: tuple[int, int]):
    from robotap.algorithms.tapir import fixture_weights, parameters
    from robotap.algorithms.tapir.config import RELEASED_CHECKPOINTS
    from robotap.tracking import tapir_checkpoint as checkpoint
    from robotap.tracking.tapir_backend import TapirTracker, TapirTrackerConfig

    path = folder / f"{variant}_checkpoint.npy"
    shapes = parameters.parameter_shapes(RELEASED_CHECKPOINTS[path.name])
    checkpoint.save_checkpoint(path, fixture_weights.recipe_params(shapes))
    config = TapirTrackerConfig(buckets=(8,), resolution=resolution)
    return TapirTracker.from_checkpoint(path, config=config, isolate=False)


def test_the_clip_refines_at_three_resolutions(reference):
    from robotap.algorithms.tapir.model import online_sizes

    assert reference["video"].shape == (6, 264, 520, 3)
    assert online_sizes(264, 520) == [(256, 256), (256, 256), (256, 360), (264, 520)]


# BootsTAPIR takes the same code path with its extra convs and costs 40 s more: it runs with
# ROBOTAP_TEST_ALL_VARIANTS=1 (it passed when the fixture was made, see above).
@pytest.mark.slow
@pytest.mark.parametrize("variant", [
    "causal_tapir",
    pytest.param("causal_bootstapir", marks=pytest.mark.skipif(
        not os.environ.get("ROBOTAP_TEST_ALL_VARIANTS"), reason="ROBOTAP_TEST_ALL_VARIANTS unset"))])
def test_online_tracking_above_256_matches_the_official_model(reference, variant, tmp_path):
    video = reference["video"]
    tracker = recipe_tracker(variant, tmp_path, (264, 520))
    features = tracker.query_features(video[:1], reference["query_points"])
    # Level 0 (256) and the three refinement resolutions' features travel with the points.
    assert sorted(features.arrays) == sorted(
        ["lowres", "hires"] + [f"{a}_{k}" for k in (1, 2, 3) for a in ("lowres", "hires")])
    tracker.set_queries(features)
    steps = [tracker.step_logits(frame) for frame in video]
    tracks = np.stack([s[0] for s in steps], axis=1)
    np.testing.assert_allclose(tracks, reference[f"{variant}_tracks"], rtol=0, atol=TRACK_ATOL)
    np.testing.assert_allclose(np.stack([s[1] for s in steps], axis=1),
                               reference[f"{variant}_occlusion"], rtol=0, atol=LOGIT_ATOL)
    np.testing.assert_allclose(np.stack([s[2] for s in steps], axis=1),
                               reference[f"{variant}_expected_dist"], rtol=0, atol=LOGIT_ATOL)
    # The resolutions must matter, or this proves nothing: at 256 the same points end far off.
    at_256 = recipe_tracker(variant, tmp_path, (256, 256))
    at_256.set_queries(at_256.query_features(video[:1], reference["query_points"]))
    tracks_256 = np.stack([at_256.step(frame)[0] for frame in video], axis=1)
    assert np.abs(tracks_256 - tracks).max() > 1.0


def test_online_step_at_256_is_the_256_step(tmp_path):
    """At TAPIR's own size the general step is the single-resolution one, to float noise."""
    import jax.numpy as jnp

    from robotap.algorithms.tapir import model
    from robotap.tracking.tapir_checkpoint import load_checkpoint

    tracker = recipe_tracker("causal_tapir", tmp_path, (256, 256))
    params = load_checkpoint(tmp_path / "causal_tapir_checkpoint.npy").model_params(jnp.float32)
    config = tracker._model_config
    rng = np.random.default_rng(3)
    frames = jnp.asarray(rng.integers(0, 256, (2, 256, 256, 3), dtype=np.uint8))
    points = jnp.asarray([[0, 40.0, 50.0], [0, 200.5, 120.25]], jnp.float32)
    one = model.jit_online_query_features(params, frames[:1], points)
    levels = model.jit_online_query_features_at(params, frames[:1], points)
    np.testing.assert_allclose(np.asarray(levels[0].lowres), np.asarray(one.lowres), atol=1e-6)
    state = model.init_online_state(config, 2)
    states = model.init_online_states(config, 2, 256, 256)
    for t in range(2):
        a = model.jit_online_step(params, config, frames[t], one, state)
        b = model.jit_online_step_at(params, config, frames[t], levels, states)
        state, states = a.state, b.states
        np.testing.assert_allclose(np.asarray(b.tracks), np.asarray(a.tracks), atol=1e-4)
        np.testing.assert_allclose(np.asarray(b.occlusion), np.asarray(a.occlusion), atol=1e-4)


def test_features_of_another_resolution_are_refused(reference, tmp_path):
    video = reference["video"]
    at_256 = recipe_tracker("causal_tapir", tmp_path, (256, 256))
    above = recipe_tracker("causal_tapir", tmp_path, (264, 520))
    features = at_256.query_features(video[:1], reference["query_points"])
    with pytest.raises(ValueError, match="264x520"):
        above.set_queries(features)


def test_a_resolution_off_the_8_px_grid_is_a_config_error():
    import msgspec

    from robotap.tracking.config_tapir import TapirTrackerConfig

    with pytest.raises(msgspec.ValidationError, match="multiple of 8"):
        msgspec.convert({"resolution": [480, 481]}, TapirTrackerConfig)
    with pytest.raises(msgspec.ValidationError, match=">= 256"):
        msgspec.convert({"resolution": [128, 128]}, TapirTrackerConfig)
