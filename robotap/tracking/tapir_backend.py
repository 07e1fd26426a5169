"""`tapir` tracker: causal TAPIR / BootsTAPIR behind the `Tracker` protocol, frame by frame.

Query features come from frames of any video (a demo), are stored as `QueryFeatures` arrays
(`lowres` [N, 256], `hires` [N, 128] float32, from the 256x256 model input) and are tracked in
the live stream with the causal state of the online model (SPEC §12, §14).
`track_features_offline` tracks such features through a whole recorded clip with the
offline model instead (dense demo tracking, `planning.dense.mode = "offline"`).

Point sets are padded to a fixed bucket (32/64/128/256 by default), so switching the active
set between stages reuses the compiled step of that bucket instead of recompiling; padded
slots compute but are never returned. `replace_queries` swaps some points' features and resets
only their causal state. Frames of any size are resized to the model's resolution (OpenCV,
area filter when shrinking; 256x256, or `TapirTrackerConfig.resolution`, above which each
step refines at more resolutions, `model.online_step_at`) and the tracks are mapped back
to the frame's pixels (x, y).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from robotap.algorithms.tapir import model
from robotap.algorithms.tapir.backbone import feature_grid
from robotap.algorithms.tapir.config import INITIAL_RESOLUTION, TapirConfig
from robotap.algorithms.tapir.layers import preprocess_frames
from robotap.algorithms.tapir.refinement import CausalState, QueryFeatureLevel, reset_points
from robotap.algorithms.tapir.sampling import sample_query_features
from robotap.algorithms.tapir.visibility import visibility_score
from robotap.arrays import pack, unpack
from robotap.tracking.checkpoint_isolation import check_pinned_sha256, read_tree_isolated
from robotap.tracking.config_tapir import TapirTrackerConfig
from robotap.tracking.protocol import QueryFeatures
from robotap.tracking.tapir_checkpoint import Checkpoint, load_checkpoint

BACKEND_NAME = "tapir"
MODEL_SIZE = INITIAL_RESOLUTION  # (height, width) the model sees
# Points times frames per chunk of the offline pass over a demo: its refinement holds a
# 64x64 correlation map per point and frame (16 KiB), ~270 MB at this size.
OFFLINE_POINT_FRAMES = 16384


DEFAULT_CONFIG = TapirTrackerConfig()


def resize_to_model(frame: np.ndarray, size: tuple[int, int] = MODEL_SIZE) -> np.ndarray:
    """[H, W, 3] uint8 -> [size[0], size[1], 3] uint8 (area filter when shrinking, bilinear
    otherwise); 256x256 unless the tracker runs at another `resolution`."""
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"frame must be [H, W, 3] uint8, got {frame.shape} {frame.dtype}")
    h, w = frame.shape[:2]
    if (h, w) == tuple(size):
        return frame
    shrink = h > size[0] or w > size[1]
    return cv2.resize(frame, (size[1], size[0]), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def _step(params: dict, config: TapirConfig, frame: jax.Array, query: QueryFeatureLevel, state: CausalState):
    out = model.online_step(params, config, frame, query, state)
    return out.tracks, visibility_score(out.occlusion, out.expected_dist), out.occlusion, out.expected_dist, out.state


_jit_step = jax.jit(_step, static_argnames=("config",), donate_argnames=("state",))


def _step_at(params: dict, config: TapirConfig, frame: jax.Array, queries: list[QueryFeatureLevel],
             states: list[CausalState]):
    out = model.online_step_at(params, config, frame, queries, states)
    return out.tracks, visibility_score(out.occlusion, out.expected_dist), out.occlusion, out.expected_dist, out.states


_jit_step_at = jax.jit(_step_at, static_argnames=("config",), donate_argnames=("states",))
_jit_reset = jax.jit(reset_points, donate_argnames=("state",))
_jit_grid = jax.jit(lambda params, frame: feature_grid(params, preprocess_frames(frame[None])))


@jax.jit
def _jit_sample(grid, points):
    return QueryFeatureLevel(
        sample_query_features(grid.lowres, points, MODEL_SIZE),
        sample_query_features(grid.hires, points, MODEL_SIZE),
    )


def _to_raster(queries: np.ndarray, t_idx: np.ndarray, scale_yx: tuple[float, float]
               ) -> np.ndarray:
    """[N, 3] (t, y, x) queries with t the frame index and y, x scaled to the model's raster."""
    scaled = queries.copy()
    scaled[:, 0] = t_idx
    scaled[:, 1:] *= np.array(scale_yx, np.float32)
    return scaled


def _check_clip(frames: np.ndarray, queries: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """frames [T, H, W, 3] uint8 and queries [N, 3] (t, y, x) checked -> (frames, queries
    float32, t [N] int64 frame indices); ValueError naming what is wrong."""
    frames = np.asarray(frames)
    queries = np.asarray(queries, dtype=np.float32)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be [T, H, W, 3] uint8, got {frames.shape} {frames.dtype}")
    if queries.ndim != 2 or queries.shape[1] != 3:
        raise ValueError(f"queries must be [N, 3] (t, y, x), got shape {queries.shape}")
    t_len = frames.shape[0]
    t_idx = np.rint(queries[:, 0]).astype(np.int64)
    if np.any(np.abs(queries[:, 0] - t_idx) > 1e-3) or np.any((t_idx < 0) | (t_idx >= t_len)):
        raise ValueError(f"query frame indices must be integers in [0, {t_len}), got "
                         f"{queries[:, 0].tolist()}")
    return frames, queries, t_idx


class TapirTracker:
    """TAPIR behind the `robotap.tracking.protocol.Tracker` protocol: frame by frame with a
    causal checkpoint (`set_queries`, `step`), and over a whole clip (`track_offline`) with
    an offline checkpoint or a causal one."""

    name = BACKEND_NAME

    def __init__(self, checkpoint: Checkpoint, config: TapirTrackerConfig = DEFAULT_CONFIG) -> None:
        if list(config.buckets) != sorted(set(config.buckets)) or not config.buckets:
            raise ValueError(f"buckets must be strictly ascending and non-empty, got {config.buckets}")
        self.checkpoint = checkpoint
        self.config = config
        dtype = jnp.bfloat16 if config.precision == "bfloat16" else jnp.float32
        self._params = checkpoint.model_params(dtype)
        self._model_config = checkpoint.config
        # Above 256x256 the step refines at more resolutions, each with its own query
        # features and causal state (`model.online_step_at`); at 256 one level serves both.
        self._size = (int(config.resolution[0]), int(config.resolution[1]))
        self._multires = self._size != MODEL_SIZE
        self._levels = len(model.online_sizes(*self._size)) if self._multires else 1
        self._count = 0
        self._bucket = 0
        self._query: QueryFeatureLevel | list[QueryFeatureLevel] | None = None
        self._lowres = [np.zeros((0, 256), np.float32) for _ in range(self._levels)]
        self._hires = [np.zeros((0, 128), np.float32) for _ in range(self._levels)]
        self._state: CausalState | list[CausalState] | None = None

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, variant: str | None = None, config: TapirTrackerConfig = DEFAULT_CONFIG,
        pinned_sha256: str = "", isolate: bool = True,
    ) -> TapirTracker:
        """Load an official checkpoint (`causal_*` files are causal unless `variant` says
        otherwise). pinned_sha256: refuse a file with other bytes; isolate: read its pickle in
        a child process, so a corrupt file cannot crash this one."""
        check_pinned_sha256(path, pinned_sha256)
        reader = read_tree_isolated if isolate else None
        return cls(load_checkpoint(path, variant=variant, read_tree=reader), config)

    @property
    def max_queries(self) -> int:
        """The most points one query set may hold (the largest bucket); callers with more
        track them in chunks (`robotap.planning.dense_tracking`)."""
        return self.config.buckets[-1]

    # -- protocol ------------------------------------------------------------------------------

    def fingerprint(self) -> str:
        """`tapir:<variant>:<sha256 of the checkpoint file>`, with `@<H>x<W>` when the model
        runs above 256x256 (its query features have more levels)."""
        if self._multires:
            return f"{self.checkpoint.fingerprint}@{self._size[0]}x{self._size[1]}"
        return self.checkpoint.fingerprint

    @property
    def count(self) -> int:
        return self._count

    @property
    def bucket(self) -> int:
        """Padded size of the current point set (0 before `set_queries`)."""
        return self._bucket

    def query_features(self, frames: np.ndarray, queries: np.ndarray) -> QueryFeatures:
        """frames: [T, H, W, 3] uint8; queries: [N, 3] (t, y, x), t a frame index, y, x pixels."""
        frames, queries, t_idx = _check_clip(frames, queries)
        height, width = frames.shape[1:3]
        n = len(queries)
        lowres = [np.zeros((n, 256), np.float32) for _ in range(self._levels)]
        hires = [np.zeros((n, 128), np.float32) for _ in range(self._levels)]
        scale = np.array([self._size[0] / height, self._size[1] / width], np.float32)
        for t in np.unique(t_idx):
            rows = np.flatnonzero(t_idx == t)
            frame = jnp.asarray(resize_to_model(frames[t], self._size))
            pts = np.zeros((self._bucket_for(len(rows)), 3), np.float32)
            pts[: len(rows), 1:] = queries[rows, 1:] * scale
            if self._multires:
                levels = model.jit_online_query_features_at(self._params, frame[None], jnp.asarray(pts))
            else:
                levels = [_jit_sample(_jit_grid(self._params, frame), jnp.asarray(pts))]
            for k, feats in enumerate(levels):
                lowres[k][rows] = np.asarray(feats.lowres)[: len(rows)]
                hires[k][rows] = np.asarray(feats.hires)[: len(rows)]
        # Level 0 keeps the 256x256 names (plans made at 256 read as before); above 256 the
        # refinement resolutions' features follow as lowres_<k> / hires_<k>.
        arrays = {"lowres": pack(lowres[0]), "hires": pack(hires[0])}
        for k in range(1, self._levels):
            arrays[f"lowres_{k}"], arrays[f"hires_{k}"] = pack(lowres[k]), pack(hires[k])
        return QueryFeatures(backend=BACKEND_NAME, fingerprint=self.fingerprint(), count=n,
                             arrays=arrays)

    def set_queries(self, features: QueryFeatures) -> None:
        """Track exactly `features` from the next frame on, every point from a zero state."""
        if not self._model_config.use_causal_conv:
            raise ValueError(
                f"{self.checkpoint.path}: the offline model {self.checkpoint.variant!r} tracks "
                "whole clips only (track_offline, robotap-track --mode offline); frame by frame "
                "needs a causal checkpoint (causal_*), or load it with variant='causal_...'")
        levels = self._unpack_levels(features)
        n = features.count
        self._bucket = self._bucket_for(n)
        self._count = n
        self._lowres = [np.zeros((self._bucket, 256), np.float32) for _ in range(self._levels)]
        self._hires = [np.zeros((self._bucket, 128), np.float32) for _ in range(self._levels)]
        for k, (lowres, hires) in enumerate(levels):
            self._lowres[k][:n], self._hires[k][:n] = lowres, hires
        self._query = self._device_query()
        self._state = (model.init_online_states(self._model_config, self._bucket, *self._size)
                       if self._multires else model.init_online_state(self._model_config, self._bucket))

    def _device_query(self) -> QueryFeatureLevel | list[QueryFeatureLevel]:
        levels = [QueryFeatureLevel(jnp.asarray(lo), jnp.asarray(hi))
                  for lo, hi in zip(self._lowres, self._hires, strict=True)]
        return levels if self._multires else levels[0]

    def replace_queries(self, indices: Sequence[int], features: QueryFeatures) -> None:
        """Give points `indices` new query features (in order) and reset only their state."""
        if self._state is None:
            raise RuntimeError("replace_queries before set_queries")
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        levels = self._unpack_levels(features)
        if len(idx) != features.count:
            raise ValueError(f"{len(idx)} indices for {features.count} query features")
        if np.any((idx < 0) | (idx >= self._count)) or len(set(idx.tolist())) != len(idx):
            raise ValueError(f"indices must be distinct and in [0, {self._count}), got {idx.tolist()}")
        for k, (lowres, hires) in enumerate(levels):
            self._lowres[k][idx], self._hires[k][idx] = lowres, hires
        self._query = self._device_query()
        reset = jnp.asarray(np.isin(np.arange(self._bucket), idx))
        if isinstance(self._state, list):
            self._state = [_jit_reset(s, reset) for s in self._state]
        else:
            self._state = _jit_reset(self._state, reset)

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Returns points [N, 2] float32 (x, y) pixels of `frame`, visibility [N] in [0, 1]."""
        tracks, vis, _, _ = self._step_all(frame)
        return tracks, vis

    def step_logits(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`LogitTracker`: points [N, 2], occlusion and expected_dist logits [N]."""
        tracks, _, occ, expd = self._step_all(frame)
        return tracks, occ, expd

    def _step_all(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Points, visibility, occlusion and expected_dist logits of one step."""
        # The frame is checked first: a bad frame is the caller's input error whatever the state.
        frame = np.asarray(frame)
        small = resize_to_model(frame, self._size)
        if self._state is None or self._query is None:
            raise RuntimeError("step before set_queries")
        step = _jit_step_at if self._multires else _jit_step
        tracks, vis, occ, expd, self._state = step(
            self._params, self._model_config, jnp.asarray(small), self._query, self._state
        )
        n = self._count
        h, w = frame.shape[:2]
        scale = np.array([w / self._size[1], h / self._size[0]], np.float32)
        return (
            np.asarray(tracks)[:n] * scale,
            np.asarray(vis, dtype=np.float32)[:n],
            np.asarray(occ)[:n],
            np.asarray(expd)[:n],
        )

    def track_offline(self, frames: np.ndarray, queries: np.ndarray, query_chunk_size: int = 64
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`OfflineTracker`: every point over the whole clip, forwards and backwards from its
        query frame at once (SPEC §15; a causal checkpoint runs its model over the clip from
        a zero state).

        frames: [T, H, W, 3] uint8; queries: [N, 3] (t, y, x), t a frame index, y, x pixels.
        The clip runs at its own size, rounded down to multiples of 8 (the backbone's
        stride): above 256x256 the refinement adds resolutions (SPEC §11). Returns tracks
        [N, T, 2] float32 (x, y) pixels of `frames`, occlusion and expected_dist logits
        [N, T] float32. Queries run in chunks of `query_chunk_size` (one compile serves all)."""
        frames, queries, t_idx = _check_clip(frames, queries)
        height, width = frames.shape[1:3]
        h8, w8 = height // 8 * 8, width // 8 * 8
        if min(h8, w8) < 8:
            raise ValueError(f"frames of {width}x{height} are smaller than TAPIR's 8 px stride")
        video = frames if (h8, w8) == (height, width) else np.stack([
            cv2.resize(f, (w8, h8), interpolation=cv2.INTER_AREA) for f in frames])
        scaled = _to_raster(queries, t_idx, (h8 / height, w8 / width))
        out = model.track_video(self._params, self._model_config, video, scaled,
                                query_chunk_size=query_chunk_size)
        back = np.array([width / w8, height / h8], np.float32)
        return (np.asarray(out.tracks, np.float32) * back,
                np.asarray(out.occlusion, np.float32), np.asarray(out.expected_dist, np.float32))

    def track_features_offline(self, frames: np.ndarray, features: QueryFeatures,
                               queries: np.ndarray, own: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray]:
        """`OfflineFeatureTracker`: `features` (made by this tracker's `query_features` in
        any video) tracked through the whole clip `frames` with the offline model (a causal
        checkpoint runs its model over the clip from a zero state).

        frames: [T, H, W, 3] uint8, resized to 256x256 as `step` does, because the features
        are the 256x256 ones (the plan's). own: [N] bool, the point was queried in this clip,
        at queries [N, 3] (t, y, x) px (other rows are not read): those are forced through
        their query, as `track_offline` does; the others are found on every frame from their
        features alone (the offline model has no start frame). Returns points [N, T, 2]
        float32 (x, y) px of `frames`, visibility [N, T] float32 in [0, 1] (as `step`'s).
        Queries run in chunks of at most OFFLINE_POINT_FRAMES // T points (memory)."""
        frames = np.asarray(frames)
        own = np.asarray(own, bool)
        queries = np.asarray(queries, np.float32)
        lowres, hires = self._unpack(features)
        n = len(lowres)
        if own.shape != (n,) or queries.shape != (n, 3):
            raise ValueError(f"track_features_offline: own {own.shape} and queries "
                             f"{queries.shape} for {n} query features; expected ({n},), ({n}, 3)")
        own_queries = np.where(own[:, None], queries, 0.0).astype(np.float32)
        frames, own_queries, t_idx = _check_clip(frames, own_queries)
        height, width = frames.shape[1:3]
        video = np.stack([resize_to_model(f) for f in frames])
        scaled = _to_raster(own_queries, t_idx, (MODEL_SIZE[0] / height, MODEL_SIZE[1] / width))
        chunk = max(1, min(n, self.max_queries, OFFLINE_POINT_FRAMES // len(frames)))
        out = model.track_video_from_features(
            self._params, self._model_config, video, QueryFeatureLevel(lowres, hires), scaled,
            own, query_chunk_size=chunk)
        back = np.array([width / MODEL_SIZE[1], height / MODEL_SIZE[0]], np.float32)
        vis = visibility_score(jnp.asarray(out.occlusion), jnp.asarray(out.expected_dist))
        return np.asarray(out.tracks, np.float32) * back, np.asarray(vis, np.float32)

    def warmup(self, buckets: Sequence[int] | None = None) -> None:
        """Compile the step of each bucket (all by default) now rather than on first use."""
        frame = jnp.zeros((*self._size, 3), jnp.uint8)
        for b in buckets or self.config.buckets:
            query = QueryFeatureLevel(jnp.zeros((b, 256)), jnp.zeros((b, 128)))
            if self._multires:
                states = model.init_online_states(self._model_config, b, *self._size)
                jax.block_until_ready(_jit_step_at(self._params, self._model_config, frame,
                                                   [query] * self._levels, states)[0])
            else:
                state = model.init_online_state(self._model_config, b)
                jax.block_until_ready(_jit_step(self._params, self._model_config, frame, query, state)[0])

    # -- helpers -------------------------------------------------------------------------------

    def _bucket_for(self, n: int) -> int:
        for b in self.config.buckets:
            if n <= b:
                return b
        raise ValueError(f"{n} query points exceed the largest bucket {self.config.buckets[-1]}")

    def _unpack_levels(self, features: QueryFeatures) -> list[tuple[np.ndarray, np.ndarray]]:
        """(lowres, hires) of every level this tracker's step reads: level 0, then above
        256x256 each refinement resolution's (`lowres_<k>`, `hires_<k>`)."""
        levels = [self._unpack(features)]
        n = features.count
        for k in range(1, self._levels):
            try:
                lowres = unpack(features.arrays[f"lowres_{k}"], what=f"query_features.arrays.lowres_{k}")
                hires = unpack(features.arrays[f"hires_{k}"], what=f"query_features.arrays.hires_{k}")
            except KeyError as e:
                raise ValueError(f"query features lack array {e.args[0]!r} (made at another "
                                 f"resolution than this tracker's {self._size})") from e
            if lowres.shape != (n, 256) or hires.shape != (n, 128):
                raise ValueError(f"query features level {k}: lowres {lowres.shape}, hires "
                                 f"{hires.shape}; expected ({n}, 256), ({n}, 128)")
            levels.append((np.asarray(lowres, np.float32), np.asarray(hires, np.float32)))
        return levels

    def _unpack(self, features: QueryFeatures) -> tuple[np.ndarray, np.ndarray]:
        if features.backend != BACKEND_NAME:
            raise ValueError(f"query features are for backend {features.backend!r}, not {BACKEND_NAME!r}")
        if features.fingerprint != self.fingerprint():
            raise ValueError(
                f"query features were made with {features.fingerprint}, this tracker is {self.fingerprint()}"
            )
        try:
            lowres = unpack(features.arrays["lowres"], what="query_features.arrays.lowres")
            hires = unpack(features.arrays["hires"], what="query_features.arrays.hires")
        except KeyError as e:
            raise ValueError(f"query features lack array {e.args[0]!r}") from e
        n = features.count
        if lowres.shape != (n, 256) or hires.shape != (n, 128):
            raise ValueError(
                f"query features: lowres {lowres.shape}, hires {hires.shape}; expected ({n}, 256), ({n}, 128)"
            )
        return np.asarray(lowres, np.float32), np.asarray(hires, np.float32)
