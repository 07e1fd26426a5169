"""PIPs-style iterative refinement: local correlations and the temporal MLP-mixer (SPEC §10, §12).

Points are a batch; the mixer mixes information only along time, through depthwise temporal
convs. Causal models pad those convs with 2 past frames: zeros offline, and online the frames
kept in an explicit `CausalState`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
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
from robotap.algorithms.tapir.parameters import mixer_block_name, ungroup
from robotap.algorithms.tapir.sampling import average_pool_2x2, local_correlations

CAUSAL_CONTEXT = 2  # past frames each causal temporal conv (kernel 3) sees


class CausalState(NamedTuple):
    """The causal context of every temporal conv for N points (SPEC §12).

    conv1_t2, conv1_t1: 12 arrays (one per mixer block) [I, N, 512], the block's LayerNorm'd
        input at frames t-2 and t-1.
    conv2_t2, conv2_t1: 12 arrays [I, N, 2048], the block's GELU output at frames t-2, t-1,
        channels in group-major order (`parameters.group_major`).
    I = num_pips_iter refinement iterations (one resolution, 256x256).

    Why this layout: a step's shift is free (the new t-2 buffers are the old t-1 buffers, so
    with donation nothing is copied), each block's new frame is written once, straight into
    its own buffer, and reads slice only along the leading axis. Only the new frame, half the
    state, is written per step. `causal_state_to_reference` gives the reference's layout.
    """

    conv1_t2: tuple[jax.Array, ...]
    conv1_t1: tuple[jax.Array, ...]
    conv2_t2: tuple[jax.Array, ...]
    conv2_t1: tuple[jax.Array, ...]


def zero_causal_state(num_iterations: int, num_points: int, dtype=jnp.float32) -> CausalState:
    """The initial state: zeros, as the reference helper builds it."""

    def zeros(width: int) -> tuple[jax.Array, ...]:
        return tuple(jnp.zeros((num_iterations, num_points, width), dtype) for _ in range(NUM_MIXER_BLOCKS))

    wide = MIXER_HIDDEN_DIM * MIXER_EXPANSION
    return CausalState(zeros(MIXER_HIDDEN_DIM), zeros(MIXER_HIDDEN_DIM), zeros(wide), zeros(wide))


def reset_points(state: CausalState, reset: jax.Array) -> CausalState:
    """Zero the context of the points where reset [N] bool is True; other points keep theirs."""
    keep = jnp.where(reset, 0.0, 1.0)[:, None]
    return jax.tree.map(lambda a: a * keep.astype(a.dtype), state)


class QueryFeatureLevel(NamedTuple):
    """Query features sampled from one resolution's grids: lowres [N, 256], hires [N, 128]."""

    lowres: jax.Array
    hires: jax.Array


class Iterate(NamedTuple):
    """One entry of the result list: positions [N, T, 2] (x, y) 256 raster, logits [N, T]."""

    positions: jax.Array
    occlusion: jax.Array
    expected_dist: jax.Array


def _temporal_taps(
    h: jax.Array, past: tuple[jax.Array, jax.Array] | None, causal: bool
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The three inputs [N, T, C] that taps 0, 1, 2 of a kernel-3 temporal conv read.

    h: [N, T, C]. Non-causal: SAME padding (taps at t-1, t, t+1, zeros outside). Causal:
    taps at t-2, t-1, t, with the 2 frames before the clip taken from `past` = (frame t-2,
    frame t-1), each [N, C], or zeros when there is no past. Online (T = 1) this reads the
    state directly instead of concatenating it.
    """
    t_len = h.shape[1]
    if not causal:
        seq = jnp.pad(h, ((0, 0), (1, 1), (0, 0)))
    elif past is None:
        seq = jnp.pad(h, ((0, 0), (CAUSAL_CONTEXT, 0), (0, 0)))
    elif t_len == 1:
        return past[0][:, None].astype(h.dtype), past[1][:, None].astype(h.dtype), h
    else:
        seq = jnp.concatenate([past[0][:, None].astype(h.dtype), past[1][:, None].astype(h.dtype), h], axis=1)
    return seq[:, 0:t_len], seq[:, 1 : t_len + 1], seq[:, 2 : t_len + 2]


def depthwise_temporal_conv(
    taps: tuple[jax.Array, jax.Array, jax.Array], w: jax.Array, b: jax.Array, multiplier: int
) -> jax.Array:
    """Kernel-3 depthwise conv over time, output channels in group-major order.

    Output channel m * C_in + c reads input channel c (the checkpoint's order is c * mult + m;
    see `parameters.group_major`). taps: `_temporal_taps`, each [N, T, C_in];
    w: [3, mult * C_in]; b: [mult * C_in] -> [N, T, mult * C_in].
    """
    n, t_len, c_in = taps[0].shape
    w3 = w.reshape(3, multiplier, c_in)
    out = sum(taps[k][:, :, None, :] * w3[k] for k in range(3))
    return out.reshape(n, t_len, multiplier * c_in) + b


def _mixer_block(
    x: jax.Array,
    p: dict,
    causal: bool,
    past1: tuple[jax.Array, jax.Array] | None = None,
    past2: tuple[jax.Array, jax.Array] | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One mixer block on x [N, T, 512]; returns (x, h, z): the block output and the inputs of
    its two temporal convs (h [N, T, 512] LayerNorm'd input, z [N, T, 2048] GELU output)."""
    h = layer_norm(x, p["ln0_scale"])
    z = gelu(depthwise_temporal_conv(_temporal_taps(h, past1, causal), p["dw1_w"], p["dw1_b"], MIXER_EXPANSION))
    y = depthwise_temporal_conv(_temporal_taps(z, past2, causal), p["dw2_w"], p["dw2_b"], 1)
    # 2048 -> 512 by summing each channel's 4 copies (the second bias enters 4 times).
    x = x + y.reshape(*y.shape[:-1], MIXER_EXPANSION, MIXER_HIDDEN_DIM).sum(-2)
    g = layer_norm(x, p["ln1_scale"])
    g = linear(gelu(linear(g, p["up_w"], p["up_b"])), p["down_w"], p["down_b"])
    return x + g, h, z


def pips_mixer(mixer: dict, inputs: jax.Array, causal: bool) -> jax.Array:
    """The temporal MLP-mixer over whole clips (zero causal context).

    inputs: [N, T, D_in] (535 or 486 wide) -> [N, T, 388] (dx, dy, d_occ, d_expd, d_feat).
    """

    def body(x, p):
        return _mixer_block(x, p, causal)[0], None

    # A scan over stacked blocks keeps the offline graph (and its compile time) small; the
    # stacking copy is negligible next to a whole clip's work.
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *mixer["blocks"])
    x = linear(inputs, mixer["linear_w"], mixer["linear_b"])
    x, _ = lax.scan(body, x, stacked)
    return linear(layer_norm(x, mixer["ln_scale"]), mixer["out_w"], mixer["out_b"])


def pips_mixer_step(
    mixer: dict, inputs: jax.Array, past: tuple[jax.Array, ...]
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The causal mixer on one new frame.

    inputs: [N, 1, D_in]; past: this iteration's (conv1_t2, conv1_t1, conv2_t2, conv2_t1),
    each 12 arrays [N, C]. Returns the output [N, 1, 388] and this frame's conv inputs,
    12 arrays h [N, 512] and 12 arrays z [N, 2048] (the next step's t-1 context). The 12 blocks are
    unrolled so that XLA reads every kernel in place (a scan would slice, i.e. copy, them).
    """

    c1_t2, c1_t1, c2_t2, c2_t1 = past
    x = linear(inputs, mixer["linear_w"], mixer["linear_b"])
    hs, zs = [], []
    for b, p in enumerate(mixer["blocks"]):
        x, h, z = _mixer_block(x, p, True, (c1_t2[b], c1_t1[b]), (c2_t2[b], c2_t1[b]))
        hs.append(h[:, 0].astype(c1_t1[b].dtype))
        zs.append(z[:, 0].astype(c2_t1[b].dtype))
    out = linear(layer_norm(x, mixer["ln_scale"]), mixer["out_w"], mixer["out_b"])
    return out, tuple(hs), tuple(zs)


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

    mixer_inputs: [4R, N, T, D_in], every iteration's mixer input; state: the new causal
    state (online step only).
    """

    iterates: list[Iterate]
    mixer_inputs: jax.Array
    state: CausalState | None


def _static_features(q: QueryFeatureLevel, t_len: int) -> jax.Array:
    """[hires | lowres] query features broadcast over time: [N, T, 384]."""
    f = jnp.concatenate([q.hires, q.lowres], axis=-1)
    return jnp.broadcast_to(f[:, None, :], (f.shape[0], t_len, f.shape[1]))


def _update(carry: tuple, out: jax.Array, step_scale: jax.Array) -> tuple:
    """Apply the mixer's output (SPEC §10.5): out[0] is dx, out[1] dy, in the level's pixels."""
    positions, occ, expd, feat = carry
    return (
        positions + out[..., :2] * step_scale,
        occ + out[..., 2],
        expd + out[..., 3],
        feat + out[..., 4:],
    )


def refine_tracks(
    params: dict,
    config: TapirConfig,
    grids: list[FeatureGrid],
    query_features: list[QueryFeatureLevel],
    initial: Iterate,
    refinement_sizes: list[tuple[int, int]],
) -> RefinementResult:
    """num_pips_iter iterations per refinement resolution over a whole clip (SPEC §10.1, §10.5).

    grids / query_features: index 0 is the initial 256 level, index r + 1 refinement level r.
    refinement_sizes: [(H, W)] image size of each refinement level. Causal models run with a
    zero context (equal to the online loop from a zero state).
    """
    n, t_len = initial.occlusion.shape
    causal = config.use_causal_conv
    positions = initial.positions
    iterates = [initial]
    mixer_inputs = []
    for r, (height, width) in enumerate(refinement_sizes):
        grid = grids[r + 1]
        step_scale = jnp.array([256.0 / width, 256.0 / height], jnp.float32)

        def body(carry, _, grid=grid, step_scale=step_scale):
            positions, occ, expd, feat = carry
            x = mixer_input(occ, expd, feat, pips_correlations(grid, feat, positions, config.pyramid_level))
            carry = _update(carry, pips_mixer(params["mixer"], x, causal), step_scale)
            return carry, (Iterate(*carry[:3]), x)

        # Each resolution restarts from the static query features and the initial logits;
        # only the positions carry over.
        carry = (positions, initial.occlusion, initial.expected_dist, _static_features(query_features[r + 1], t_len))
        carry, (its, xin) = lax.scan(body, carry, None, length=config.num_pips_iter)
        positions = carry[0]
        iterates.extend(Iterate(*(a[k] for a in its)) for k in range(config.num_pips_iter))
        mixer_inputs.append(xin)
    return RefinementResult(iterates, jnp.concatenate(mixer_inputs), None)


def refine_step(
    params: dict,
    config: TapirConfig,
    grid: FeatureGrid,
    query: QueryFeatureLevel,
    initial: Iterate,
    state: CausalState,
    size: tuple[int, int] = (256, 256),
) -> RefinementResult:
    """The online refinement of one new frame at one resolution, causal models.

    grid: the frame's grids [1, ...] at `size` (H, W) (256x256, or a refinement resolution
    above it, SPEC §11); query: features sampled from the query frame's grid of that size;
    initial: the estimate to refine [N, 1, ...] (positions in 256 raster, as at every
    resolution); state: this resolution's context left by the previous frame.
    """
    # The mixer's position update is in the level's own pixels (SPEC §10.5); 1 at 256.
    step_scale = jnp.array([256.0 / size[1], 256.0 / size[0]], jnp.float32)

    def body(tracks, past):
        positions, occ, expd, feat = tracks
        x = mixer_input(occ, expd, feat, pips_correlations(grid, feat, positions, config.pyramid_level))
        out, h, z = pips_mixer_step(params["mixer"], x, past)
        tracks = _update(tracks, out, step_scale)
        return tracks, (Iterate(*tracks[:3]), x, h, z)

    tracks = (initial.positions, initial.occlusion, initial.expected_dist, _static_features(query, 1))
    _, (its, xin, h, z) = lax.scan(body, tracks, tuple(state))
    # Shift by one frame: the old t-1 buffers become t-2 untouched.
    new_state = CausalState(state.conv1_t1, h, state.conv2_t1, z)
    iterates = [initial, *(Iterate(*(a[k] for a in its)) for k in range(config.num_pips_iter))]
    return RefinementResult(iterates, xin, new_state)


def causal_state_to_reference(state: CausalState, batch_index: bool = True) -> list[dict[str, np.ndarray]]:
    """The reference's layout: a list of I dicts `tapir/~/pips_mlp_mixer/<blk>_causal_{1,2}`.

    Each value is (1, N, 2, C) (B = 1), time oldest first, conv2 channels in the checkpoint's
    order.
    """
    def blocks(t2, t1):  # -> [I, 12, N, 2, C]
        return np.stack([np.stack([np.asarray(a), np.asarray(b)], axis=2) for a, b in zip(t2, t1, strict=True)], axis=1)

    conv1 = blocks(state.conv1_t2, state.conv1_t1)
    conv2 = ungroup(blocks(state.conv2_t2, state.conv2_t1))
    out = []
    for i in range(conv1.shape[0]):
        d = {}
        for b in range(NUM_MIXER_BLOCKS):
            key = f"tapir/~/pips_mlp_mixer/{mixer_block_name(b)}"
            d[key + "_causal_1"] = conv1[i, b][None] if batch_index else conv1[i, b]
            d[key + "_causal_2"] = conv2[i, b][None] if batch_index else conv2[i, b]
        out.append(d)
    return out
