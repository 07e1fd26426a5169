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
    qf = query_features_from_grids(grids, query_points, image_size)
    return track_with_query_features(params, config, grids, qf, query_points, image_size,
                                     query_constraint)


def track_with_query_features(
    params: dict,
    config: TapirConfig,
    grids: list[FeatureGrid],
    query_features: list[QueryFeatureLevel],
    query_points: jax.Array,
    image_size: tuple[int, int],
    query_constraint: bool | jax.Array = True,
) -> TrackOutputs:
    """The offline pass from given query features (SPEC §9-§11): initial estimate from the
    cost volume of every frame, refinement, the mean over resolutions.

    grids: `offline_feature_grids` of a video of image_size (H, W). query_features: one
    level per grid, [N, 256] / [N, 128]; they may come from another video (cross-video
    tracking: the offline model uses a query only through its features, on every frame
    alike). query_points: [N, 3] float32 (t, y, x) pixels of this video, read only where the
    constraint applies. query_constraint: a bool, or [N] bool per point, forcing the initial
    estimate through the point's query at frame round(t) (SPEC §9.5; only meaningful for a
    query made in this video).
    """
    height, width = image_size
    sizes = refinement_resolutions(height, width)
    if len(query_features) != len(grids):
        raise ValueError(f"{len(query_features)} query-feature levels for {len(grids)} grids")
    init = initial_estimate(
        params["heads"], query_features[0].lowres, grids[0].lowres, config.softmax_temperature)
    # A traced flag (not a Python branch) lets one compile serve both modes.
    constrained = jnp.asarray(query_constraint)
    if constrained.ndim == 1:
        constrained = constrained[:, None, None]
    positions = jnp.where(
        constrained,
        constrain_to_queries(init.positions, query_points, (height, width)),
        init.positions,
    )
    first = Iterate(positions, init.occlusion, init.expected_dist)
    result = refine_tracks(params, config, grids, query_features, first, sizes)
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
        query_features,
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


def _check_chunk_size(query_chunk_size: int) -> None:
    if query_chunk_size < 1:
        raise ValueError(f"query_chunk_size must be >= 1, got {query_chunk_size}")


def _in_chunks(run, per_point: list[np.ndarray], t_len: int, query_chunk_size: int) -> VideoTracks:
    """run(*chunk) -> (tracks, occlusion, expected_dist) of query_chunk_size points, over
    per-point host arrays [N, ...] cut into fixed-size chunks (the last one zero-padded, so
    that one compile serves every chunk; padded rows are computed and dropped)."""
    n = len(per_point[0])
    parts = []
    for start in range(0, n, query_chunk_size):
        chunk = []
        for a in per_point:
            padded = np.zeros((query_chunk_size, *a.shape[1:]), a.dtype)
            padded[: min(n - start, query_chunk_size)] = a[start : start + query_chunk_size]
            chunk.append(jnp.asarray(padded))
        out = run(*chunk)
        parts.append([np.asarray(a)[: min(n - start, query_chunk_size)] for a in out])
    if not parts:
        return VideoTracks(np.zeros((0, t_len, 2), np.float32), np.zeros((0, t_len), np.float32),
                           np.zeros((0, t_len), np.float32))
    return VideoTracks(*(np.concatenate(p) for p in zip(*parts, strict=True)))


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
    _check_chunk_size(query_chunk_size)
    grids = _jit_grids(params, jnp.asarray(video))
    size = tuple(int(s) for s in video.shape[1:3])

    def run(points):
        return _jit_chunk(params, config, grids, points, size, query_constraint)

    return _in_chunks(run, [np.asarray(query_points, np.float32)], video.shape[0], query_chunk_size)


def _grid_256(params: dict, video: jax.Array) -> FeatureGrid:
    return video_feature_grids(params, preprocess_frames(video), [INITIAL_RESOLUTION])[0]


def _features_chunk_outputs(params, config, grid, lowres, hires, query_points, constrained):
    # At 256x256 the initial and the one refinement level are the same grid and the same
    # features; passing the grid once keeps one copy of a long clip's grids in memory.
    out = track_with_query_features(params, config, [grid, grid],
                                    [QueryFeatureLevel(lowres, hires)] * 2, query_points,
                                    INITIAL_RESOLUTION, constrained)
    return out.tracks, out.occlusion, out.expected_dist


_jit_grid_256 = jax.jit(_grid_256)
_jit_features_chunk = jax.jit(_features_chunk_outputs, static_argnames=("config",))


def track_video_from_features(
    params: dict,
    config: TapirConfig,
    video: np.ndarray,
    query: QueryFeatureLevel,
    query_points: np.ndarray,
    constrained: np.ndarray,
    query_chunk_size: int = 64,
) -> VideoTracks:
    """The offline pass over a 256x256 clip for query features made elsewhere (another
    video: cross-video tracking), the backbone run once and the queries in fixed-size chunks.

    video: [T, 256, 256, 3] uint8. query: lowres [N, 256], hires [N, 128] (the 256x256
    features of `online_query_features` / the trackers' `query_features`; above 256 the
    refinement would need each resolution's own features, which these are not).
    query_points: [N, 3] (t, y, x) 256 raster, read where constrained [N] bool is True (points
    queried in this video, forced through their query as `track_video` does).
    """
    _check_chunk_size(query_chunk_size)
    if tuple(video.shape[1:3]) != INITIAL_RESOLUTION:
        raise ValueError(f"track_video_from_features: the clip must be 256x256 (the query "
                         f"features' resolution), got {tuple(video.shape[1:3])}")
    n = len(query_points)
    lowres, hires = (np.asarray(a, np.float32) for a in query)
    if lowres.shape != (n, 256) or hires.shape != (n, 128) or np.shape(constrained) != (n,):
        raise ValueError(f"track_video_from_features: lowres {lowres.shape}, hires "
                         f"{hires.shape}, constrained {np.shape(constrained)} for {n} points")
    grid = _jit_grid_256(params, jnp.asarray(video))

    def run(lo, hi, points, flags):
        return _jit_features_chunk(params, config, grid, lo, hi, points, flags)

    per_point = [lowres, hires, np.asarray(query_points, np.float32), np.asarray(constrained, bool)]
    return _in_chunks(run, per_point, video.shape[0], query_chunk_size)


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


# ---- online above 256x256: refinement at more resolutions (SPEC §11, online) -----------------


def online_sizes(height: int, width: int) -> list[tuple[int, int]]:
    """The grids' sizes of an online step on (height, width) frames: the initial 256x256,
    then each refinement resolution (`refinement_resolutions`)."""
    check_size(height, width)
    return [INITIAL_RESOLUTION, *refinement_resolutions(height, width)]


def online_query_features_at(
    params: dict, frames: jax.Array, query_points: jax.Array
) -> list[QueryFeatureLevel]:
    """Query features of every grid an online step at the frames' size uses.

    frames: [F, H, W, 3] uint8 (H, W multiples of 8, at least 256); query_points: [N, 3]
    float32 (t, y, x) pixels of those frames. Returns one level per entry of
    `online_sizes(H, W)` (at 256x256 two equal levels, `online_query_features` twice).
    """
    height, width = frames.shape[1:3]
    grids = video_feature_grids(params, preprocess_frames(frames), online_sizes(height, width))
    return query_features_from_grids(grids, query_points, (height, width))


def init_online_states(config: TapirConfig, num_points: int, height: int, width: int
                       ) -> list[CausalState]:
    """Zero causal state for N points, one per refinement resolution of (height, width)."""
    return [zero_causal_state(config.num_pips_iter, num_points)
            for _ in refinement_resolutions(height, width)]


class OnlineStepAt(NamedTuple):
    """tracks: [N, 2] (x, y) pixels of the frame; occlusion, expected_dist: [N] logits (the last
    iterate of the last resolution, as the official live demo reads the prediction);
    states: one causal state per refinement resolution, for the next step."""

    tracks: jax.Array
    occlusion: jax.Array
    expected_dist: jax.Array
    states: list[CausalState]


def online_step_at(
    params: dict,
    config: TapirConfig,
    frame: jax.Array,
    queries: list[QueryFeatureLevel],
    states: list[CausalState],
) -> OnlineStepAt:
    """Track N points into one more frame of any size (causal models): the initial estimate
    at 256x256, then `num_pips_iter` refinement iterations at each refinement resolution in
    turn, each with its own query features and causal state; positions carry from one
    resolution to the next, the logits restart from the initial estimate's (SPEC §11).

    frame: [H, W, 3] uint8; queries: `online_query_features_at` of frames of this size;
    states: `init_online_states`, or the previous step's. At 256x256 this is `online_step`.
    """
    if not config.use_causal_conv:
        raise ValueError("online_step_at needs a causal model (config.use_causal_conv=True)")
    height, width = frame.shape[:2]
    sizes = online_sizes(height, width)
    if len(queries) != len(sizes) or len(states) != len(sizes) - 1:
        raise ValueError(f"online_step_at: a {height}x{width} frame needs {len(sizes)} query "
                         f"levels and {len(sizes) - 1} states, got {len(queries)} and {len(states)}")
    grids = video_feature_grids(params, preprocess_frames(frame[None]), sizes)
    init = initial_estimate(params["heads"], queries[0].lowres, grids[0].lowres,
                            config.softmax_temperature)
    positions, last, new_states = init.positions, None, []
    for r, size in enumerate(sizes[1:]):
        start = Iterate(positions, init.occlusion, init.expected_dist)
        result = refine_step(params, config, grids[r + 1], queries[r + 1], start, states[r], size)
        last = result.iterates[-1]
        positions = last.positions
        new_states.append(result.state)
    assert last is not None
    return OnlineStepAt(_to_pixels(last.positions[:, 0], height, width), last.occlusion[:, 0],
                        last.expected_dist[:, 0], new_states)


jit_track_offline = jax.jit(track_offline, static_argnames=("config",))
jit_online_query_features = jax.jit(online_query_features)
jit_online_step = jax.jit(online_step, static_argnames=("config",), donate_argnames=("state",))
jit_online_query_features_at = jax.jit(online_query_features_at)
jit_online_step_at = jax.jit(online_step_at, static_argnames=("config",), donate_argnames=("states",))
