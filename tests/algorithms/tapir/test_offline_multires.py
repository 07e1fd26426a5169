"""Offline TAPIR above 256x256 (SPEC §11: several refinement resolutions, the answer the mean
over them) against the official implementation, through `TapirTracker.track_offline`.

The fixture `fixtures/fixture_offline_multires.npz` was made with the official haiku code,
google-deepmind/tapnet at commit c2cbab81cc06092b5f05bfe2da7bfec54e2079c9 (the commit SPEC.md
was written from), run with jax/jaxlib 0.10.2 (CPU), dm-haiku 0.0.17, numpy 2.4.6, chex,
einops 0.8.2, float32:

- weights: the SPEC §16 recipe over every entry of `params_tapir_offline.json` /
  `params_bootstapir_offline.json` (the same weights `fixture_weights.recipe_params` gives);
  `tapir_model.ParameterizedTAPIR(params, {}, tapir_kwargs=<that JSON's tapir_kwargs>)`:
  TAPIR `pyramid_level=0`; BootsTAPIR `pyramid_level=1, extra_convs=True,
  softmax_temperature=10.0`; `bilinear_interp_with_depthwise_conv=False`.
- call: as `colabs/tapir_demo.ipynb`'s `inference`, under `jax.jit`:
  `tapir(video=preprocess_frames(video)[None], query_points=queries[None],
  is_training=False, query_chunk_size=32)` with the default `refinement_resolutions=None`,
  so the model picks `model_utils.generate_default_resolutions((264, 520), (256, 256))` =
  [(256, 256), (256, 360), (264, 520)] (stored as `refinement_resolutions`): 3 resolutions,
  12 PIPs iterations, an intermediate level of another aspect ratio, and internal antialiased
  resizes of a non-square clip to 256x256 and 256x360.
- video `video`: uint8 (6, 264, 520, 3), SHA-256 of the bytes bfa4c638d5afb524e3e621890745
  2b32491ed658e1585c5ac2b475e68d49ce69; the SPEC §18.1 recipe scaled up, with
  `default_rng(20240601)`: a (328, 584) canvas at 128, 4 sinusoids per channel (fy, fx ~
  U(0.02, 0.2), phase ~ U(0, 2pi), amp ~ U(10, 30)), 60 rectangles (h, w ~ integers(8, 48),
  y0, x0, colour ~ U(0, 255)^3), frame t cropped at (3t, 5t), the 40x40 checkered square
  pasted at (40 + 6t, 150 + 4t), rounded and clipped.
- queries `query_points` (t, y, x) px of the clip: five on frame 0, one each on frames 2, 3
  and 5, near borders and fractional; nudged by a few pixels so that no initial heatmap of
  either model has a top-1/top-2 logit gap under 0.15 (about 700 times the logit noise
  between implementations, SPEC §18.3), i.e. no argmax can flip.
- outputs per model `<m>_{tracks, occlusion, expected_dist, visible}` ([8, 6, 2], [8, 6]: the
  resolution mean), `<m>_unrefined_{tracks,occlusion}_0_4_8` (the initial estimate and the
  last iterate of resolutions 0 and 1, to localise a failure), and
  `<m>_nonjit_minus_jit_tracks_maxabs` (the reference's own eager-vs-jit noise, <= 3.7e-4 px).

Measured (2 cores): ours vs official, tracks <= 1.9e-4 px, occlusion <= 1.9e-5, expected_dist
<= 3.4e-5 for both models; no change to our code was needed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

FIXTURE = Path(__file__).parent / "fixtures" / "fixture_offline_multires.npz"
TRACK_ATOL = 1e-3  # px, the project's bound against the reference
LOGIT_ATOL = 1e-3
CHECKPOINT_FILES = {"tapir_offline": "tapir_checkpoint_panning.npy",
                    "bootstapir_offline": "bootstapir_checkpoint_v2.npy"}


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    with np.load(FIXTURE) as z:
        return dict(z)


def recipe_tracker(name: str, folder: Path):
    """A tracker over the recipe weights, written as the official checkpoint file."""
    from robotap.algorithms.tapir import fixture_weights, parameters
    from robotap.algorithms.tapir.config import RELEASED_CHECKPOINTS
    from robotap.tracking import tapir_checkpoint as checkpoint
    from robotap.tracking.tapir_backend import TapirTracker

    path = folder / CHECKPOINT_FILES[name]
    config = RELEASED_CHECKPOINTS[CHECKPOINT_FILES[name]]
    checkpoint.save_checkpoint(path, fixture_weights.recipe_params(parameters.parameter_shapes(config)))
    return TapirTracker.from_checkpoint(path, isolate=False)


def test_the_fixture_clip_takes_three_refinement_resolutions(reference):
    from robotap.algorithms.tapir.resolutions import refinement_resolutions

    assert reference["video"].shape == (6, 264, 520, 3)
    assert refinement_resolutions(264, 520) == [tuple(r) for r in reference["refinement_resolutions"]]
    assert len(reference["refinement_resolutions"]) == 3


@pytest.mark.parametrize("name", ["tapir_offline", pytest.param("bootstapir_offline", marks=pytest.mark.slow)])
def test_offline_tracking_above_256_matches_the_official_model(reference, name, tmp_path):
    from robotap.algorithms.tapir.visibility import is_visible

    tracker = recipe_tracker(name, tmp_path)
    # One chunk of exactly the 8 queries: the cheapest compile (chunking is tested elsewhere).
    tracks, occlusion, expected_dist = tracker.track_offline(
        reference["video"], reference["query_points"], query_chunk_size=8)
    want = reference[f"{name}_tracks"]
    np.testing.assert_allclose(tracks, want, rtol=0, atol=TRACK_ATOL)
    np.testing.assert_allclose(occlusion, reference[f"{name}_occlusion"], rtol=0, atol=LOGIT_ATOL)
    np.testing.assert_allclose(expected_dist, reference[f"{name}_expected_dist"], rtol=0,
                               atol=LOGIT_ATOL)
    np.testing.assert_array_equal(np.asarray(is_visible(occlusion, expected_dist)),
                                  reference[f"{name}_visible"])
    # The resolutions must matter here, or the check proves nothing: the mean over three
    # resolutions is far from the first resolution's last iterate.
    assert np.abs(want - reference[f"{name}_unrefined_tracks_0_4_8"][1]).max() > 1.0
