"""Multi-resolution rules (SPEC §11) and the visibility post-processing (SPEC §13)."""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from robotap.algorithms.tapir.cost_volume import soft_argmax
from robotap.algorithms.tapir.resolutions import check_size, refinement_resolutions
from robotap.algorithms.tapir.sampling import (
    average_pool_2x2,
    local_correlations,
    sample_query_features,
)
from robotap.algorithms.tapir.visibility import is_visible, visibility_score


def test_refinement_resolutions() -> None:
    assert refinement_resolutions(256, 256) == [(256, 256)]
    assert refinement_resolutions(512, 512) == [(256, 256), (512, 512)]
    # 480x640: L = ceil(log2(640/256)) + 1 = 3; middle level 256*sqrt(1.875)=350.5 -> 344,
    # 256*sqrt(2.5)=404.8 -> 400.
    assert refinement_resolutions(480, 640) == [(256, 256), (344, 400), (480, 640)]
    # Smaller than 256: L = ceil(log2(0.5)) + 1 = 0 <= 1.
    assert refinement_resolutions(128, 128) == [(256, 256)]
    with pytest.raises(ValueError, match="multiple of 8"):
        check_size(250, 256)


def test_visibility_postprocess_matches_reference(tapir_specs: Path) -> None:
    f = np.load(tapir_specs / "fixture_metrics.npz")
    occ, expd = f["postprocess_occlusion_logits"], f["postprocess_expected_dist_logits"]
    assert np.array_equal(np.asarray(is_visible(occ, expd)), f["postprocess_visible"])
    # Exact boundary: (0, 0) -> 0.25, (-log 3, 0) -> 0.375; both not visible.
    np.testing.assert_allclose(visibility_score(jnp.array([0.0, -1.0986123]), jnp.zeros(2)), [0.25, 0.375], atol=1e-6)


def test_soft_argmax_window_is_strict_radius_5() -> None:
    probs = np.zeros((32, 32), np.float32)
    probs[10, 10] = 0.5
    probs[10, 15] = 0.25  # (0, 5) cells away: excluded (25 is not < 25)
    probs[14, 12] = 0.25  # (4, 2): included
    x, y = np.asarray(soft_argmax(jnp.asarray(probs)))
    np.testing.assert_allclose([x, y], [(0.5 * 10.5 + 0.25 * 12.5) / 0.75, (0.5 * 10.5 + 0.25 * 14.5) / 0.75], atol=1e-5)


def test_query_sampling_uses_raster_centres_and_clamps() -> None:
    grid = jnp.arange(4 * 4, dtype=jnp.float32).reshape(1, 4, 4, 1)  # value = 4 * row + col
    # A 16x16 image on a 4x4 grid: pixel centre (x, y) = (6, 2) -> index (u, v) = (0, 1).
    q = jnp.array([[0.0, 2.0, 6.0], [0.0, 4.0, 4.0], [0.0, 0.0, 16.0]])
    out = np.asarray(sample_query_features(grid, q, (16, 16)))[:, 0]
    # (y, x) = (4, 4) -> (u, v) = (0.5, 0.5): mean of cells 0, 1, 4, 5 = 2.5;
    # (0, 16) -> (-0.5, 3.5): clamped to row 0, col 3 = 3.
    np.testing.assert_allclose(out, [1.0, 2.5, 3.0], atol=1e-6)


def test_local_correlations_zero_border_and_order() -> None:
    corr = jnp.arange(8 * 8, dtype=jnp.float32).reshape(1, 1, 8, 8) + 1.0  # 8 * row + col + 1
    # 256 raster on an 8x8 map: cell (row 0, col 1) centre at x = 1.5 * 32 = 48, y = 16.
    pos = jnp.array([[[48.0, 16.0]]])
    patch = np.asarray(local_correlations(corr, pos)).reshape(7, 7)
    assert patch[3, 3] == 2.0  # the centre cell
    assert patch[3, 4] == 3.0  # dx = +1: next column (dy-major order)
    assert patch[4, 3] == 10.0  # dy = +1: next row
    assert np.all(patch[:3] == 0.0)  # rows -3..-1 are outside: zero border
    assert patch[3, 0] == 0.0 and patch[3, 1] == 0.0 and patch[3, 2] == 1.0  # cols -2, -1 outside
    # Half a cell right: linear blend of neighbours.
    half = np.asarray(local_correlations(corr, pos + jnp.array([16.0, 0.0]))).reshape(7, 7)
    assert half[3, 3] == 2.5
    pooled = np.asarray(average_pool_2x2(jnp.arange(25.0).reshape(5, 5)))
    np.testing.assert_allclose(pooled, [[3.0, 5.0], [13.0, 15.0]])
