"""PIPs-style iterative refinement: local correlations and the temporal MLP-mixer (SPEC §10, §12).

Points are a batch; the mixer mixes information only along time, through depthwise temporal
convs. Causal models pad those convs with 2 past frames, which online come from an explicit
`CausalState` instead of zeros.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from robotap.algorithms.tapir.backbone import FeatureGrid
from robotap.algorithms.tapir.config import (
    HIRES_DIM,
    MIXER_EXPANSION,
    MIXER_HIDDEN_DIM,
    NUM_MIXER_BLOCKS,
    TapirConfig,
)
from robotap.algorithms.tapir.layers import gelu, layer_norm, linear
from robotap.algorithms.tapir.sampling import average_pool_2x2, local_correlations

CAUSAL_CONTEXT = 2  # past frames each causal temporal conv (kernel 3) sees


class CausalState(NamedTuple):
    """The causal context of every temporal conv for N points (SPEC §12).

    conv1: [I, 12, N, 2, 512], the last 2 frames of each block's LayerNorm'd input.
    conv2: [I, 12, N, 2, 2048], the last 2 frames of each block's GELU output.
    I = num_pips_iter * R refinement iterations; axis 3 is time, oldest first.
    """

    conv1: jax.Array
    conv2: jax.Array


def zero_causal_state(num_iterations: int, num_points: int, dtype=jnp.float32) -> CausalState:
    """The initial state: zeros, as the reference helper builds it."""
    wide = MIXER_HIDDEN_DIM * MIXER_EXPANSION
    return CausalState(
        jnp.zeros((num_iterations, NUM_MIXER_BLOCKS, num_points, CAUSAL_CONTEXT, MIXER_HIDDEN_DIM), dtype),
        jnp.zeros((num_iterations, NUM_MIXER_BLOCKS, num_points, CAUSAL_CONTEXT, wide), dtype),
    )


class QueryFeatureLevel(NamedTuple):
    """Query features sampled from one resolution's grids: lowres [N, 256], hires [N, 128]."""

    lowres: jax.Array
    hires: jax.Array


class Iterate(NamedTuple):
    """One entry of the result list: positions [N, T, 2] (x, y) 256 raster, logits [N, T]."""

    positions: jax.Array
    occlusion: jax.Array
    expected_dist: jax.Array


def _temporal_context(
    h: jax.Array, state: jax.Array | None, causal: bool
) -> tuple[jax.Array, jax.Array | None]:
    """h: [N, T, C] -> (sequence [N, T + 2, C] for a VALID conv, new state [N, 2, C] or None)."""
    if not causal:
        return jnp.pad(h, ((0, 0), (1, 1), (0, 0))), None
    seq = jnp.concatenate([state.astype(h.dtype), h], axis=1)
    return seq, seq[:, -CAUSAL_CONTEXT:]


def depthwise_temporal_conv(seq: jax.Array, w: jax.Array, b: jax.Array, multiplier: int) -> jax.Array:
    """VALID kernel-3 depthwise conv over time; output channel j reads input channel j // multiplier.

    seq: [N, T + 2, C_in]; w: [3, C_in * multiplier]; b: [C_in * multiplier] -> [N, T, C_out].
    """
    n, t_pad, c_in = seq.shape
    t_len = t_pad - 2
    w3 = w.reshape(3, c_in, multiplier)
    out = sum(seq[:, k : k + t_len, :, None] * w3[k] for k in range(3))
    return out.reshape(n, t_len, c_in * multiplier) + b


def _mixer_block(
    x: jax.Array, p: dict, causal: bool, s1: jax.Array | None, s2: jax.Array | None
) -> tuple[jax.Array, jax.Array | None, jax.Array | None]:
    h = layer_norm(x, p["ln0_scale"])
    seq, s1 = _temporal_context(h, s1, causal)
    z = gelu(depthwise_temporal_conv(seq, p["dw1_w"], p["dw1_b"], MIXER_EXPANSION))
    seq, s2 = _temporal_context(z, s2, causal)
    z = depthwise_temporal_conv(seq, p["dw2_w"], p["dw2_b"], 1)
    # 2048 -> 512 by summing groups of 4 consecutive channels (the bias enters 4 times).
    y = z.reshape(*z.shape[:-1], MIXER_HIDDEN_DIM, MIXER_EXPANSION).sum(-1)
    x = x + y
    h = layer_norm(x, p["ln1_scale"])
    h = linear(gelu(linear(h, p["up_w"], p["up_b"])), p["down_w"], p["down_b"])
    return x + h, s1, s2


def pips_mixer(
    mixer: dict,
    inputs: jax.Array,
    causal: bool,
    state: tuple[jax.Array, jax.Array] | None = None,
) -> tuple[jax.Array, tuple[jax.Array, jax.Array] | None]:
    """The temporal MLP-mixer.

    inputs: [N, T, D_in] (535 or 486 wide). state: ([12, N, 2, 512], [12, N, 2, 2048]) causal
    context of this iteration (required when causal). Returns [N, T, 388] and the new state.
    """
    x = linear(inputs, mixer["linear_w"], mixer["linear_b"])
    if causal:

        def body(x, xs):
            p, s1, s2 = xs
            x, s1, s2 = _mixer_block(x, p, True, s1, s2)
            return x, (s1, s2)

        x, new_state = lax.scan(body, x, (mixer["blocks"], state[0], state[1]))
    else:

        def body(x, p):
            x, _, _ = _mixer_block(x, p, False, None, None)
            return x, None

        x, _ = lax.scan(body, x, mixer["blocks"])
        new_state = None
    x = layer_norm(x, mixer["ln_scale"])
    return linear(x, mixer["out_w"], mixer["out_b"]), new_state


def pips_correlations(
    grid: FeatureGrid, feat: jax.Array, positions: jax.Array, pyramid_level: int
) -> jax.Array:
    """Local correlations of each point's feature with its frame's grids around its position.

    grid: [T, ...] grids of one resolution; feat: [N, T, 384] = [hires 128 | lowres 256];
    positions: [N, T, 2] (x, y) 256 raster. Returns [N, T, 49 * (2 + pyramid_level)]:
    hires, lowres, then each 2x2-pooled lowres level.
    """
    hires_map = jnp.einsum("ntc,thwc->nthw", feat[..., :HIRES_DIM], grid.hires)
    lowres_map = jnp.einsum("ntc,thwc->nthw", feat[..., HIRES_DIM:], grid.lowres)
    corrs = [local_correlations(hires_map, positions), local_correlations(lowres_map, positions)]
    pooled = lowres_map
    for _ in range(pyramid_level):
        pooled = average_pool_2x2(pooled)
        corrs.append(local_correlations(pooled, positions))
    return jnp.concatenate(corrs, axis=-1)


def mixer_input(occlusion: jax.Array, expected_dist: jax.Array, feat: jax.Array, corr: jax.Array) -> jax.Array:
    """[0, 0, occ, expd, feat 384, corr ...] per (n, t): the position slots are always zero."""
    zeros = jnp.zeros((*occlusion.shape, 2), feat.dtype)
    return jnp.concatenate([zeros, occlusion[..., None], expected_dist[..., None], feat, corr], axis=-1)


class RefinementResult(NamedTuple):
    """iterates: initial estimate then one entry per PIPs iteration (4R + 1 entries).

    mixer_inputs: the mixer input of every iteration [N, T, D_in]; state: new causal state.
    """

    iterates: list[Iterate]
    mixer_inputs: list[jax.Array]
    state: CausalState | None


def refine_tracks(
    params: dict,
    config: TapirConfig,
    grids: list[FeatureGrid],
    query_features: list[QueryFeatureLevel],
    initial: Iterate,
    refinement_sizes: list[tuple[int, int]],
    state: CausalState | None = None,
) -> RefinementResult:
    """Run num_pips_iter iterations per refinement resolution (SPEC §10.1, §10.5).

    grids / query_features: index 0 is the initial 256 level, index r + 1 refinement level r.
    refinement_sizes: [(H, W)] image size of each refinement level.
    state: causal context (causal models; zeros if None).
    """
    n, t_len = initial.occlusion.shape
    num_iter = config.num_pips_iter * len(refinement_sizes)
    causal = config.use_causal_conv
    if causal and state is None:
        state = zero_causal_state(num_iter, n)
    iterates = [initial]
    mixer_inputs = []
    new_conv1, new_conv2 = [], []
    positions = initial.positions
    occ = expd = feat = None
    for i in range(num_iter):
        lvl = i // config.num_pips_iter + 1
        if i % config.num_pips_iter == 0:
            q = query_features[lvl]
            feat = jnp.broadcast_to(
                jnp.concatenate([q.hires, q.lowres], axis=-1)[:, None, :], (n, t_len, q.hires.shape[-1] + q.lowres.shape[-1])
            )
            occ, expd = initial.occlusion, initial.expected_dist
        corr = pips_correlations(grids[lvl], feat, positions, config.pyramid_level)
        x = mixer_input(occ, expd, feat, corr)
        mixer_inputs.append(x)
        iter_state = (state.conv1[i], state.conv2[i]) if causal else None
        out, iter_state = pips_mixer(params["mixer"], x, causal, iter_state)
        if causal:
            new_conv1.append(iter_state[0])
            new_conv2.append(iter_state[1])
        height, width = refinement_sizes[lvl - 1]
        positions = positions + out[..., :2] * jnp.array([256.0 / width, 256.0 / height], out.dtype)
        occ = occ + out[..., 2]
        expd = expd + out[..., 3]
        feat = feat + out[..., 4:]
        iterates.append(Iterate(positions, occ, expd))
    new_state = CausalState(jnp.stack(new_conv1), jnp.stack(new_conv2)) if causal else None
    return RefinementResult(iterates, mixer_inputs, new_state)
