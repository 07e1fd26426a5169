"""TAPIR end to end: the offline pass over a clip and the online (causal) per-frame step.

Pure functions of (params, config, inputs); `params` is `parameters.prepare_params`'s pytree and
`config` a static `TapirConfig`. The batch of the reference (B = 1) is dropped: a video is
[T, H, W, 3], queries [N, 3] (t, y, x), tracks [N, T, 2] (x, y).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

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


def offline_feature_grids(params: dict, video: jax.Array) -> list[FeatureGrid]:
    """Grids of a whole clip for the offline pass: [256] + refinement resolutions (SPEC §11).

    video: [T, H, W, 3] uint8 (H, W multiples of 8).
    """
    _, height, width, _ = video.shape
    check_size(height, width)
    sizes = refinement_resolutions(height, width)
    return video_feature_grids(params, preprocess_frames(video), [INITIAL_RESOLUTION, *sizes])


def track_from_grids(
    params: dict,
    config: TapirConfig,
    grids: list[FeatureGrid],
    query_points: jax.Array,
    image_size: tuple[int, int],
    query_constraint: bool | jax.Array = True,
) -> TrackOutputs:
    """The offline pass after the backbone: query features, initial estimate, refinement.

    grids: `offline_feature_grids` of a video of image_size (H, W); query_points: [N, 3]
    float32 (t, y, x) pixels of that video.
    """
    height, width = image_size
    sizes = refinement_resolutions(height, width)
    qf = query_features_from_grids(grids, query_points, (height, width))
    init = initial_estimate(params["heads"], qf[0].lowres, grids[0].lowres, config.softmax_temperature)
    # A traced flag (not a Python branch) lets one compile serve both modes.
    positions = jnp.where(
        jnp.asarray(query_constraint),
        constrain_to_queries(init.positions, query_points, (height, width)),
        init.positions,
    )
    first = Iterate(positions, init.occlusion, init.expected_dist)
    result = refine_tracks(params, config, grids, qf, first, sizes)
    # The answer is the mean over resolutions of each resolution's last iterate.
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


def track_offline(
    params: dict,
    config: TapirConfig,
    video: jax.Array,
    query_points: jax.Array,
    query_constraint: bool | jax.Array = True,
) -> TrackOutputs:
    """The offline `__call__` (SPEC §15) on a whole clip, all queries at once.

    video: [T, H, W, 3] uint8 (H, W multiples of 8). query_points: [N, 3] float32 (t, y, x)
    pixels of `video`. query_constraint: force the initial estimate through each query.
    For causal models this is the causal model run on the clip with a zero state.
    Long clips with many queries: use `track_video`, which chunks the queries.
    """
    grids = offline_feature_grids(params, video)
    return track_from_grids(params, config, grids, query_points, video.shape[1:3], query_constraint)


class VideoTracks(NamedTuple):
    """Host arrays: tracks [N, T, 2] (x, y) input pixels; occlusion, expected_dist [N, T] logits."""

    tracks: np.ndarray
    occlusion: np.ndarray
    expected_dist: np.ndarray


_jit_grids = jax.jit(offline_feature_grids)


def _chunk_outputs(params, config, grids, query_points, image_size, query_constraint):
    out = track_from_grids(params, config, grids, query_points, image_size, query_constraint)
    return out.tracks, out.occlusion, out.expected_dist


_jit_chunk = jax.jit(_chunk_outputs, static_argnames=("config", "image_size"))


def track_video(
    params: dict,
    config: TapirConfig,
    video: np.ndarray,
    query_points: np.ndarray,
    query_chunk_size: int = 64,
    query_constraint: bool = True,
) -> VideoTracks:
    """The offline pass with the backbone run once and the queries in fixed-size chunks
    (the last one padded), so memory stays bounded and one compile serves every chunk.
    Chunking does not change the results (points are independent).

    video: [T, H, W, 3] uint8; query_points: [N, 3] (t, y, x) pixels of `video`.
    """
    if query_chunk_size < 1:
        raise ValueError(f"query_chunk_size must be >= 1, got {query_chunk_size}")
    query_points = np.asarray(query_points, np.float32)
    n = len(query_points)
    grids = _jit_grids(params, jnp.asarray(video))
    size = tuple(int(s) for s in video.shape[1:3])
    parts = []
    for start in range(0, n, query_chunk_size):
        chunk = query_points[start : start + query_chunk_size]
        padded = np.zeros((query_chunk_size, 3), np.float32)
        padded[: len(chunk)] = chunk
        out = _jit_chunk(params, config, grids, jnp.asarray(padded), size, query_constraint)
        parts.append([np.asarray(a)[: len(chunk)] for a in out])
    if not parts:
        t_len = video.shape[0]
        return VideoTracks(np.zeros((0, t_len, 2), np.float32), np.zeros((0, t_len), np.float32), np.zeros((0, t_len), np.float32))
    return VideoTracks(*(np.concatenate(p) for p in zip(*parts, strict=True)))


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


jit_track_offline = jax.jit(track_offline, static_argnames=("config",))
jit_online_query_features = jax.jit(online_query_features)
jit_online_step = jax.jit(online_step, static_argnames=("config",), donate_argnames=("state",))
