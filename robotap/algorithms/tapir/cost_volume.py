"""Initial track estimate from the global cost volume (SPEC §9).

For each query and frame: dot products of the lowres query feature with the frame's lowres
grid, a small conv head turning them into a heatmap, a soft argmax around its peak, and an
occlusion / expected-distance head.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import nn

from robotap.algorithms.tapir.layers import conv2d, linear

SOFT_ARGMAX_RADIUS = 5.0  # cells of the lowres grid; strict < radius^2 on squared distance
SOFTMAX_FLOOR = 1e-12


class InitialEstimate(NamedTuple):
    """positions: [N, T, 2] (x, y) 256x256 raster; occlusion, expected_dist: [N, T] logits.

    cost_volume: [N, T, h, w]; heatmap_logits: [N, T, h, w] (logits x temperature).
    """

    positions: jax.Array
    occlusion: jax.Array
    expected_dist: jax.Array
    cost_volume: jax.Array
    heatmap_logits: jax.Array


def cost_volume(query_lowres: jax.Array, lowres: jax.Array) -> jax.Array:
    """query_lowres: [N, C]; lowres: [T, h, w, C] -> [N, T, h, w] dot products."""
    return jnp.einsum("nc,thwc->nthw", query_lowres, lowres)


def soft_argmax(probs: jax.Array) -> jax.Array:
    """Probability-weighted mean of cell centres near the peak.

    probs: [..., h, w] softmax over each map. Cells within a squared centre distance < 25 of
    the (first) argmax cell count; returns [..., 2] (x, y) in grid-cell units.
    """
    h, w = probs.shape[-2:]
    flat = probs.reshape(*probs.shape[:-2], h * w)
    peak = jnp.argmax(flat, axis=-1)
    peak_y = (peak // w).astype(probs.dtype)[..., None, None]
    peak_x = (peak % w).astype(probs.dtype)[..., None, None]
    ys = jnp.arange(h, dtype=probs.dtype)[:, None]
    xs = jnp.arange(w, dtype=probs.dtype)[None, :]
    near = (jnp.square(ys - peak_y) + jnp.square(xs - peak_x)) < SOFT_ARGMAX_RADIUS**2
    p = jnp.where(near, probs, 0.0)
    total = jnp.maximum(jnp.sum(p, axis=(-2, -1)), SOFTMAX_FLOOR)
    x = jnp.sum(p * (xs + 0.5), axis=(-2, -1)) / total
    y = jnp.sum(p * (ys + 0.5), axis=(-2, -1)) / total
    return jnp.stack([x, y], axis=-1)


def initial_estimate(
    heads: dict, query_lowres: jax.Array, lowres: jax.Array, softmax_temperature: float
) -> InitialEstimate:
    """query_lowres: [N, 256] level-0 query features; lowres: [T, 32, 32, 256] level-0 grid."""
    cv = cost_volume(query_lowres, lowres)
    n, t, h, w = cv.shape
    maps = cv.reshape(n * t, h, w, 1)
    h1 = nn.relu(conv2d(maps, heads["cost_volume_regression_1"]["w"], heads["cost_volume_regression_1"]["b"]))
    logits = conv2d(h1, heads["cost_volume_regression_2"]["w"], heads["cost_volume_regression_2"]["b"])
    logits = logits.reshape(n, t, h, w) * softmax_temperature
    probs = nn.softmax(logits.reshape(n, t, h * w), axis=-1).reshape(n, t, h, w)
    positions = soft_argmax(probs) * jnp.array([256.0 / w, 256.0 / h], dtype=jnp.float32)

    o = conv2d(h1, heads["cost_volume_occlusion_1"]["w"], heads["cost_volume_occlusion_1"]["b"], stride=2)
    o = jnp.mean(nn.relu(o), axis=(1, 2))
    o = nn.relu(linear(o, heads["cost_volume_occlusion_2"]["w"], heads["cost_volume_occlusion_2"]["b"]))
    o = linear(o, heads["occlusion_out"]["w"], heads["occlusion_out"]["b"]).reshape(n, t, 2)
    return InitialEstimate(positions, o[..., 0], o[..., 1], cv, logits)


def constrain_to_queries(
    positions: jax.Array, query_points: jax.Array, image_size: tuple[int, int]
) -> jax.Array:
    """Force each track through its own query at frame round(t_q) (offline path, SPEC §9.5).

    positions: [N, T, 2] (x, y) 256 raster; query_points: [N, 3] (t, y, x) pixels of a video
    of image_size (H, W).
    """
    height, width = image_size
    t_len = positions.shape[1]
    query_xy = jnp.stack(
        [query_points[:, 2] * (256.0 / width), query_points[:, 1] * (256.0 / height)], axis=-1
    )
    at_query = jnp.round(query_points[:, 0]).astype(jnp.int32)[:, None] == jnp.arange(t_len)[None, :]
    return jnp.where(at_query[..., None], query_xy[:, None, :], positions)
