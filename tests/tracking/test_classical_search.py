"""The classical tracker's search primitives, made cheaper without changing what they return:
the masked median of neighbour motions, the template search's early rejection, and the
local search's cached templates."""

from __future__ import annotations

import numpy as np
import pytest

from robotap.tracking import classical_image as im
from robotap.tracking.classical_points import PointSet, masked_median
from robotap.tracking.config_classical import ClassicalTrackerConfig


@pytest.mark.parametrize("seed", range(6))
def test_masked_median_is_nanmedian_of_the_selection(seed):
    rng = np.random.default_rng(seed)
    for _ in range(40):
        s, rows = int(rng.integers(1, 900)), int(rng.integers(1, 40))
        values = (rng.normal(size=(s, 2)) * rng.choice([0.01, 1.0, 30.0])).astype(np.float32)
        if rng.random() < 0.5:
            values = np.round(values, 1)  # ties
        mask = rng.random((rows, s)) < rng.choice([0.005, 0.1, 0.7])
        mask[~mask.any(axis=1), int(rng.integers(s))] = True
        expected = np.nanmedian(np.where(mask[:, :, None], values[None], np.nan), axis=1)
        got = masked_median(values, mask)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, expected.astype(np.float32))


def test_masked_median_odd_and_even_counts():
    values = np.array([[4.0], [1.0], [3.0], [2.0]], np.float32)
    mask = np.array([[1, 1, 1, 0], [1, 1, 1, 1], [0, 0, 1, 0]], bool)
    np.testing.assert_array_equal(masked_median(values, mask)[:, 0], [3.0, 2.5, 3.0])


def _scene(seed=0):
    rng = np.random.default_rng(seed)
    gray = (rng.random((120, 160)) * 255).astype(np.uint8)
    return gray, gray.astype(np.float32)


def test_match_template_accept_keeps_the_score_and_drops_only_the_location():
    gray, gray32 = _scene()
    template = im.patch(gray, np.array([80.0, 60.0]), 8)
    noisy = template + np.random.default_rng(1).normal(0, 40, template.shape).astype(np.float32)
    for tmpl in (template, noisy):
        full = im.match_template(gray, tmpl, np.array([78.0, 61.0]), 16)
        assert full is not None and full[0] is not None
        # The float32 frame is the same frame: the same answer.
        same = im.match_template(gray32, tmpl, np.array([78.0, 61.0]), 16)
        np.testing.assert_array_equal(same[0], full[0])
        assert same[1] == full[1]
        above = im.match_template(gray32, tmpl, np.array([78.0, 61.0]), 16, accept=full[1])
        np.testing.assert_array_equal(above[0], full[0])
        below = im.match_template(gray32, tmpl, np.array([78.0, 61.0]), 16,
                                  accept=np.nextafter(full[1], 2.0))
        assert below[0] is None and below[1] == full[1]
    # The exact patch is found where it was cut, to a fraction of a pixel.
    xy, score = im.match_template(gray32, template, np.array([78.0, 61.0]), 16)
    assert score > 0.99 and np.abs(xy - [80.0, 60.0]).max() < 0.5


def test_local_search_template_follows_the_warp():
    """A lost point's warped template is made once and made again when its warp changes."""
    gray, _ = _scene(2)
    cfg = ClassicalTrackerConfig()
    r = cfg.patch_radius_px
    xy = np.array([[80.0, 60.0], [50.0, 40.0]], np.float32)
    big = im.patches(gray, xy, 2 * r)
    features = {"query_xy": xy + 0.5, "frame_hw": np.tile([120.0, 160.0], (2, 1)).astype(np.float32),
                "patches": big}
    state = PointSet(features, cfg, (120, 160), None)
    state.acquired[:] = True
    zoom = np.array([[1.1, 0.0], [0.0, 1.1]], np.float32)
    state.warp[0] = zoom
    lost = np.array([0, 1])
    state._local_search(gray, lost)
    expected = im.warp_patch(big[0], 1.0, 0.0, r, 2 * r, zoom)
    np.testing.assert_array_equal(state.template[0], expected)
    assert np.isnan(state.template_warp[1]).all()  # an unwarped point uses its reference
    turn = np.array([[0.95, -0.2], [0.2, 0.95]], np.float32)
    state.warp[0] = turn
    state.visible[:] = False
    state._local_search(gray, lost)
    np.testing.assert_array_equal(state.template[0],
                                  im.warp_patch(big[0], 1.0, 0.0, r, 2 * r, turn))
    # A renewed reference drops the template made from the old one.
    state._renew_reference(gray, np.array([0]))
    assert np.isnan(state.template_warp[0]).all()
