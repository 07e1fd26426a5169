"""The classical tracker's image primitives, spelt for speed, give the bits of the plain numpy
they replace (a plan built from the same demos must not change with them)."""

import numpy as np

from robotap.tracking import classical_image as im


def test_pairwise_distances_equal_numpy_norm_bit_for_bit():
    rng = np.random.default_rng(0)
    for dtype in (np.float32, np.float64):
        a = (rng.normal(size=(300, 2)) * 200).astype(dtype)
        b = (rng.normal(size=(170, 2)) * 200).astype(dtype)
        got = im.pairwise_distances(a, b)
        assert got.dtype == dtype and got.shape == (300, 170)
        np.testing.assert_array_equal(got, np.linalg.norm(a[:, None] - b[None], axis=-1))


def test_normalised_tiles_equal_numpy_mean_and_std_bit_for_bit():
    rng = np.random.default_rng(1)
    for n in (1, 7):
        tiles = (rng.uniform(0, 255, size=(n, 17, 17)) * rng.uniform(0.1, 1.0)).astype(np.float32)
        mean = tiles.mean(axis=(1, 2), keepdims=True)
        std = tiles.std(axis=(1, 2), keepdims=True)
        plain = np.clip(np.round((tiles - mean) * (40.0 / np.maximum(std, 1.0)) + 128.0), 0, 255)
        np.testing.assert_array_equal(im.normalised_tiles(tiles), plain.astype(np.uint8))


def test_warped_patches_equal_one_warp_per_point():
    import cv2

    rng = np.random.default_rng(2)
    gray = rng.integers(0, 256, size=(120, 160), dtype=np.uint8)
    xy = rng.uniform(10, 110, size=(9, 2)).astype(np.float32)
    angle = rng.uniform(-0.5, 0.5, size=9)
    zoom = rng.uniform(0.8, 1.25, size=9)
    warps = np.stack([np.array([[c, -s], [s, c]]) * z for c, s, z in
                      zip(np.cos(angle), np.sin(angle), zoom, strict=True)]).astype(np.float32)
    got = im.warped_patches(gray, xy, warps, 4)
    for k in range(9):
        m = np.zeros((2, 3))
        m[:, :2] = warps[k]
        m[:, 2] = xy[k] - warps[k] @ np.array([4.0, 4.0])
        one = cv2.warpAffine(gray, m, (9, 9), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_REPLICATE).astype(np.float32)
        np.testing.assert_array_equal(got[k], one)


def test_a_rejected_match_skips_the_ambiguity_check_only_when_asked():
    rng = np.random.default_rng(3)
    gray = rng.uniform(0, 255, size=(80, 80)).astype(np.float32)
    template = gray[30:39, 40:49].copy()
    centre = np.array([44.0, 34.0])
    # Found: the same position and score either way.
    a = im.match_template(gray, template, centre, 6, accept=0.9)
    b = im.match_template(gray, template, centre, 6, accept=0.9, score_if_rejected=False)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1] > 0.99
    # Rejected (nothing correlates at 0.9 with noise): both reject; only the default ran the
    # ambiguity check, which never raises the score.
    noise = rng.uniform(0, 255, size=(9, 9)).astype(np.float32)
    a = im.match_template(gray, noise, centre, 6, accept=0.9)
    b = im.match_template(gray, noise, centre, 6, accept=0.9, score_if_rejected=False)
    assert a is not None and b is not None and a[0] is None and b[0] is None
    assert a[1] <= b[1] < 0.9
