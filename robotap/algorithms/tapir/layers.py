"""Small neural-network primitives with the reference's exact numerics (SPEC §5-§7, §10.4).

Matmul and conv operands take the kernel's dtype (float32, or bfloat16 in the reduced-precision
mode) and accumulate in float32; norms are always float32.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

NORM_EPS = 1e-5
L2_FLOOR = 1e-12


def conv2d(x: jax.Array, w: jax.Array, b: jax.Array | None = None, stride: int = 1) -> jax.Array:
    """NHWC x HWIO cross-correlation with XLA SAME padding (extra zero at bottom/right)."""
    y = lax.conv_general_dilated(
        x.astype(w.dtype),
        w,
        window_strides=(stride, stride),
        padding="SAME",
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        preferred_element_type=jnp.float32,
    )
    return y if b is None else y + b


def linear(x: jax.Array, w: jax.Array, b: jax.Array | None = None) -> jax.Array:
    """x @ w + b with w (c_in, c_out)."""
    y = jnp.matmul(x.astype(w.dtype), w, preferred_element_type=jnp.float32)
    return y if b is None else y + b


def gelu(x: jax.Array) -> jax.Array:
    """The tanh approximation, as everywhere in TAPIR (SPEC §6)."""
    return jax.nn.gelu(x, approximate=True)


def instance_norm(x: jax.Array, scale: jax.Array, offset: jax.Array) -> jax.Array:
    """Per sample and channel over H, W of NHWC x; biased two-pass variance, eps 1e-5."""
    mean = jnp.mean(x, axis=(1, 2), keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=(1, 2), keepdims=True)
    return (x - mean) * (scale * lax.rsqrt(var + NORM_EPS)) + offset


def layer_norm(x: jax.Array, scale: jax.Array, offset: jax.Array | None = None) -> jax.Array:
    """Over the last axis; biased two-pass variance, eps 1e-5; offset only where it exists."""
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    y = (x - mean) * scale * lax.rsqrt(var + NORM_EPS)
    return y if offset is None else y + offset


def l2_normalize(x: jax.Array) -> jax.Array:
    """x / sqrt(max(sum_c x^2, 1e-12)) over the last axis (SPEC §7)."""
    return x / jnp.sqrt(jnp.maximum(jnp.sum(jnp.square(x), axis=-1, keepdims=True), L2_FLOOR))


def preprocess_frames(frames: jax.Array) -> jax.Array:
    """uint8 RGB [0, 255] -> float32 [-1, 1] as x / 255 * 2 - 1, in that order (SPEC §4)."""
    return frames.astype(jnp.float32) / 255.0 * 2.0 - 1.0
