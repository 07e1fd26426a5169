"""TAPIR end to end: the offline pass over a clip and the online (causal) per-frame step.

Pure functions of (params, config, inputs); `params` is `parameters.prepare_params`'s pytree and
`config` a static `TapirConfig`. The batch of the reference (B = 1) is dropped: a video is
[T, H, W, 3], queries [N, 3] (t, y, x), tracks [N, T, 2] (x, y).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from robotap.algorithms.tapir.backbone import FeatureGrid, feature_grid
from robotap.algorithms.tapir.config import INITIAL_RESOLUTION, TapirConfig
from robotap.algorithms.tapir.cost_volume import constrain_to_queries, initial_estimate
from robotap.algorithms.tapir.layers import preprocess_frames
from robotap.algorithms.tapir.refinement import (
    CausalState,
    Iterate,
    QueryFeatureLevel,
    refine_step,
    refine_tracks,
    zero_causal_state,
)
from robotap.algorithms.tapir.resolutions import check_size, refinement_resolutions, resize_video
from robotap.algorithms.tapir.sampling import sample_query_features

FRAME_CHUNK = 8  # frames per backbone call in the offline pass (bounds activation memory)


def video_feature_grids(
    params: dict, frames: jax.Array, sizes: list[tuple[int, int]]
) -> list[FeatureGrid]:
    """Grids of a video at each size; a size equal to the previous one reuses its grid.

    frames: [T, H, W, 3] float32 in [-1, 1].
    """
    grids: list[FeatureGrid] = []
    previous = None
    for size in sizes:
        check_size(*size, what=f"resolution {size}")
        if size == previous:
            grids.append(grids[-1])
            continue
        resized = resize_video(frames, size)
        if resized.shape[0] <= FRAME_CHUNK:
            grids.append(feature_grid(params, resized))
        else:
            per_frame = jax.lax.map(
                lambda f: feature_grid(params, f[None]), resized, batch_size=FRAME_CHUNK
            )
            grids.append(FeatureGrid(per_frame.lowres[:, 0], per_frame.hires[:, 0]))
        previous = size
    return grids


def query_features_from_grids(
    grids: list[FeatureGrid], query_points: jax.Array, image_size: tuple[int, int]
) -> list[QueryFeatureLevel]:
    """query_points: [N, 3] (t, y, x) pixels of the video (image_size (H, W)) the grids came from."""
    return [
        QueryFeatureLevel(
            sample_query_features(g.lowres, query_points, image_size),
            sample_query_features(g.hires, query_points, image_size),
        )
        for g in grids
    ]


class TrackOutputs(NamedTuple):
    """tracks: [N, T, 2] (x, y) pixels of the input video; occlusion, expected_dist: [N, T] logits.

    iterates: every list entry (initial, then each PIPs iteration), tracks in input pixels.
    mixer_inputs: each iteration's mixer input [N, T, D_in]; state: causal state (causal models).
    """

    tracks: jax.Array
    occlusion: jax.Array
    expected_dist: jax.Array
    iterates: list[Iterate]
    mixer_inputs: list[jax.Array]
    initial_cost_volume: jax.Array
    initial_heatmap_logits: jax.Array
    query_features: list[QueryFeatureLevel]
    state: CausalState | None


def _to_pixels(positions: jax.Array, height: int, width: int) -> jax.Array:
    return positions * jnp.array([width / 256.0, height / 256.0], positions.dtype)


def track_offline(
    params: dict,
    config: TapirConfig,
    video: jax.Array,
    query_points: jax.Array,
    query_constraint: bool = True,
) -> TrackOutputs:
    """The offline `__call__` (SPEC §15) on a whole clip.

    video: [T, H, W, 3] uint8 (H, W multiples of 8). query_points: [N, 3] float32 (t, y, x)
    pixels of `video`. query_constraint: force the initial estimate through each query.
    For causal models this is the causal model run on the clip with a zero state.
    """
    t_len, height, width, _ = video.shape
    frames = preprocess_frames(video)
    sizes = refinement_resolutions(height, width)
    grids = video_feature_grids(params, frames, [INITIAL_RESOLUTION, *sizes])
    qf = query_features_from_grids(grids, query_points, (height, width))
    init = initial_estimate(params["heads"], qf[0].lowres, grids[0].lowres, config.softmax_temperature)
    positions = init.positions
    if query_constraint:
        positions = constrain_to_queries(positions, query_points, (height, width))
    first = Iterate(positions, init.occlusion, init.expected_dist)
    result = refine_tracks(params, config, grids, qf, first, sizes)
    last = [result.iterates[(r + 1) * config.num_pips_iter] for r in range(len(sizes))]
    mean = [jnp.mean(jnp.stack(x), axis=0) for x in zip(*last, strict=True)]
    iterates = [
        Iterate(_to_pixels(it.positions, height, width), it.occlusion, it.expected_dist)
        for it in result.iterates
    ]
    return TrackOutputs(
        _to_pixels(mean[0], height, width),
        mean[1],
        mean[2],
        iterates,
        result.mixer_inputs,
        init.cost_volume,
        init.heatmap_logits,
        qf,
        result.state,
    )


# ---- online (causal) API at the internal 256x256 resolution (SPEC §14) ----------------------


def online_query_features(params: dict, frames: jax.Array, query_points: jax.Array) -> QueryFeatureLevel:
    """Query features for tracking in another stream.

    frames: [F, 256, 256, 3] uint8, the frames the queries' t index into.
    query_points: [N, 3] float32 (t, y, x), 256x256 raster. Returns lowres [N, 256], hires [N, 128]
    (at 256 every resolution entry is the same).
    """
    if tuple(frames.shape[1:3]) != INITIAL_RESOLUTION:
        raise ValueError(f"online_query_features: frames must be 256x256, got {frames.shape[1:3]}")
    grid = feature_grid(params, preprocess_frames(frames))
    return QueryFeatureLevel(
        sample_query_features(grid.lowres, query_points, INITIAL_RESOLUTION),
        sample_query_features(grid.hires, query_points, INITIAL_RESOLUTION),
    )


def init_online_state(config: TapirConfig, num_points: int) -> CausalState:
    """Zero causal state for N points at 256 (one refinement resolution)."""
    return zero_causal_state(config.num_pips_iter, num_points)


class OnlineStep(NamedTuple):
    """tracks: [N, 2] (x, y) 256 raster; occlusion, expected_dist: [N] logits.

    iterates: every list entry for this frame, each with T = 1; state: the causal state to
    pass to the next step.
    """

    tracks: jax.Array
    occlusion: jax.Array
    expected_dist: jax.Array
    iterates: list[Iterate]
    state: CausalState


def online_step(
    params: dict,
    config: TapirConfig,
    frame: jax.Array,
    query: QueryFeatureLevel,
    state: CausalState,
) -> OnlineStep:
    """Track N points into one more frame (causal models).

    frame: [256, 256, 3] uint8; query: `online_query_features`; state: the previous step's
    (or `init_online_state`). No query constraint applies online.
    """
    if not config.use_causal_conv:
        raise ValueError("online_step needs a causal model (config.use_causal_conv=True)")
    if tuple(frame.shape[:2]) != INITIAL_RESOLUTION:
        raise ValueError(f"online_step: frame must be 256x256, got {frame.shape[:2]}")
    grid = feature_grid(params, preprocess_frames(frame[None]))
    init = initial_estimate(params["heads"], query.lowres, grid.lowres, config.softmax_temperature)
    first = Iterate(init.positions, init.occlusion, init.expected_dist)
    result = refine_step(params, config, grid, query, first, state)
    last = result.iterates[-1]
    return OnlineStep(last.positions[:, 0], last.occlusion[:, 0], last.expected_dist[:, 0], result.iterates, result.state)


jit_track_offline = jax.jit(track_offline, static_argnames=("config", "query_constraint"))
jit_online_query_features = jax.jit(online_query_features)
jit_online_step = jax.jit(online_step, static_argnames=("config",), donate_argnames=("state",))
