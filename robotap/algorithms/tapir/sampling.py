"""Sampling feature grids at raster positions (SPEC §3, §8, §10.2).

Raster coordinates: pixel (row i, col j) covers [j, j+1) x [i, i+1). A grid of size (h, w)
covering an image of size (H, W) is indexed at u = y * h / H - 0.5, v = x * w / W - 0.5.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from robotap.algorithms.tapir.config import PATCH_RADIUS


def sample_query_features(
    grid: jax.Array, query_points: jax.Array, image_size: tuple[int, int]
) -> jax.Array:
    """Trilinear interpolation with clamped indices (the query-feature rule, SPEC §8).

    grid: [T, h, w, C] feature grid of a video of image_size (H, W) pixels.
    query_points: [N, 3] float32 (t, y, x): t a frame index, y, x raster pixels of that video.
    Returns [N, C] (not renormalised).
    """
    t_len, h, w, _ = grid.shape
    height, width = image_size
    coords = (
        query_points[:, 0],
        query_points[:, 1] * (h / height) - 0.5,
        query_points[:, 2] * (w / width) - 0.5,
    )
    sizes = (t_len, h, w)
    lows, fracs = [], []
    for c in coords:
        lo = jnp.floor(c)
        lows.append(lo.astype(jnp.int32))
        fracs.append(c - lo)
    out = 0.0
    for dt in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                idx, weight = [], 1.0
                for axis, d in enumerate((dt, dy, dx)):
                    idx.append(jnp.clip(lows[axis] + d, 0, sizes[axis] - 1))
                    weight = weight * (fracs[axis] if d else 1.0 - fracs[axis])
                out = out + weight[:, None] * grid[idx[0], idx[1], idx[2]]
    return out


def patch_interpolation_weights(coord: jax.Array, size: int) -> jax.Array:
    """Linear-interpolation weights of the 7 taps coord + d, d = -3..3, on an axis of `size` cells.

    coord: [...] index-space position (cell centres at integers).
    Returns [..., 7, size]: row a holds the weights of cells floor(c)+d and floor(c)+d+1;
    cells outside [0, size) get no row, which is the ZERO border mode of patch sampling.
    """
    lo = jnp.floor(coord)
    frac = (coord - lo)[..., None, None]
    offsets = jnp.arange(-PATCH_RADIUS, PATCH_RADIUS + 1, dtype=jnp.int32)
    first = lo.astype(jnp.int32)[..., None] + offsets  # [..., 7]
    cells = jnp.arange(size, dtype=jnp.int32)
    at_lo = (cells == first[..., None]).astype(coord.dtype)
    at_hi = (cells == first[..., None] + 1).astype(coord.dtype)
    return (1.0 - frac) * at_lo + frac * at_hi


def local_correlations(corr_map: jax.Array, positions: jax.Array) -> jax.Array:
    """Bilinear 7x7 patches of correlation maps around each track position (SPEC §10.2).

    Sampling is linear, so sampling the dot-product map equals the dot product of the sampled
    features: this replaces the reference's per-channel gathers by two small matmuls.
    corr_map: [N, T, h, w], the correlation of point n's query vector with frame t's grid.
    positions: [N, T, 2] (x, y) in 256x256 raster coordinates.
    Returns [N, T, 49], offsets in (dy, dx) row-major order, dy and dx in -3..3 cells.
    """
    n, t, h, w = corr_map.shape
    u = positions[..., 1] * (h / 256.0) - 0.5
    v = positions[..., 0] * (w / 256.0) - 0.5
    rows = patch_interpolation_weights(u, h)  # [N, T, 7, h]
    cols = patch_interpolation_weights(v, w)  # [N, T, 7, w]
    tmp = jnp.einsum("ntar,ntrc->ntac", rows, corr_map)
    patch = jnp.einsum("ntac,ntbc->ntab", tmp, cols)
    return patch.reshape(n, t, -1)


def average_pool_2x2(corr_map: jax.Array) -> jax.Array:
    """2x2 mean, stride 2, VALID (odd sizes drop the last row/column): [..., h, w] -> [..., h/2, w/2].

    Pooling the correlation map equals correlating with the pooled grid (both are linear).
    """
    h, w = corr_map.shape[-2:]
    h2, w2 = h // 2, w // 2
    c = corr_map[..., : 2 * h2, : 2 * w2]
    c = c.reshape(*c.shape[:-2], h2, 2, w2, 2)
    return jnp.mean(c, axis=(-3, -1))
