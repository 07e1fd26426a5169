"""From the model's two logits to visibility (SPEC §13)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import nn


def visibility_score(occlusion: jax.Array, expected_dist: jax.Array) -> jax.Array:
    """(1 - sigmoid(occlusion)) * (1 - sigmoid(expected_dist)) in [0, 1]; same shape as inputs."""
    return (1.0 - nn.sigmoid(occlusion)) * (1.0 - nn.sigmoid(expected_dist))


def is_visible(occlusion: jax.Array, expected_dist: jax.Array) -> jax.Array:
    """The demos' rule: visibility_score > 0.5, strict."""
    return visibility_score(jnp.asarray(occlusion), jnp.asarray(expected_dist)) > 0.5
