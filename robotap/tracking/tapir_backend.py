"""`tapir` tracker: causal TAPIR / BootsTAPIR behind the `Tracker` protocol, frame by frame.

Query features come from frames of any video (a demo), are stored as `QueryFeatures` arrays
(`lowres` [N, 256], `hires` [N, 128] float32, from the 256x256 model input) and are tracked in
the live stream with the causal state of the online model (SPEC §12, §14).
`track_features_offline` tracks such features through a whole recorded clip with the
offline model instead (dense demo tracking, `planning.dense.mode = "offline"`).

Point sets are padded to a fixed bucket (32/64/128/256 by default), so switching the active
set between stages reuses the compiled step of that bucket instead of recompiling; padded
slots compute but are never returned. `replace_queries` swaps some points' features and resets
only their causal state. Frames of any size are resized to 256x256 for the model (OpenCV,
area filter when shrinking) and the tracks are mapped back to the frame's pixels (x, y).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Literal

import cv2
import jax
import jax.numpy as jnp
import msgspec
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
from robotap.tracking.protocol import QueryFeatures
from robotap.tracking.tapir_checkpoint import Checkpoint, load_checkpoint

BACKEND_NAME = "tapir"
MODEL_SIZE = INITIAL_RESOLUTION  # (height, width) the model sees
# Points times frames per chunk of the offline pass over a demo: its refinement holds a
# 64x64 correlation map per point and frame (16 KiB), ~270 MB at this size.
OFFLINE_POINT_FRAMES = 16384


class TapirTrackerConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """buckets: padded point-set sizes, ascending (the largest is the most points tracked).
    precision: `float32` (matches the reference) or `bfloat16` (matmul operands only; faster
    on CPUs with AMX/AVX512-BF16, deviation reported by `robotap-bench tracker`).
    """

    buckets: tuple[Annotated[int, msgspec.Meta(ge=1, le=4096)], ...] = (32, 64, 128, 256)
    precision: Literal["float32", "bfloat16"] = "float32"


DEFAULT_CONFIG = TapirTrackerConfig()


def resize_to_model(frame: np.ndarray) -> np.ndarray:
    """[H, W, 3] uint8 -> [256, 256, 3] uint8 (area filter when shrinking, bilinear otherwise)."""
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"frame must be [H, W, 3] uint8, got {frame.shape} {frame.dtype}")
    h, w = frame.shape[:2]
    if (h, w) == MODEL_SIZE:
        return frame
    shrink = h > MODEL_SIZE[0] or w > MODEL_SIZE[1]
    return cv2.resize(frame, MODEL_SIZE[::-1], interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def _step(params: dict, config: TapirConfig, frame: jax.Array, query: QueryFeatureLevel, state: CausalState):
    out = model.online_step(params, config, frame, query, state)
    return out.tracks, visibility_score(out.occlusion, out.expected_dist), out.occlusion, out.expected_dist, out.state


_jit_step = jax.jit(_step, static_argnames=("config",), donate_argnames=("state",))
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
        self._count = 0
        self._bucket = 0
        self._query: QueryFeatureLevel | None = None
        self._lowres = np.zeros((0, 256), np.float32)
        self._hires = np.zeros((0, 128), np.float32)
        self._state: CausalState | None = None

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
        """`tapir:<variant>:<sha256 of the checkpoint file>`."""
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
        lowres = np.zeros((n, 256), np.float32)
        hires = np.zeros((n, 128), np.float32)
        scale = np.array([MODEL_SIZE[0] / height, MODEL_SIZE[1] / width], np.float32)
        for t in np.unique(t_idx):
            rows = np.flatnonzero(t_idx == t)
            grid = _jit_grid(self._params, jnp.asarray(resize_to_model(frames[t])))
            pts = np.zeros((self._bucket_for(len(rows)), 3), np.float32)
            pts[: len(rows), 1:] = queries[rows, 1:] * scale
            feats = _jit_sample(grid, jnp.asarray(pts))
            lowres[rows] = np.asarray(feats.lowres)[: len(rows)]
            hires[rows] = np.asarray(feats.hires)[: len(rows)]
        return QueryFeatures(
            backend=BACKEND_NAME,
            fingerprint=self.fingerprint(),
            count=n,
            arrays={"lowres": pack(lowres), "hires": pack(hires)},
        )

    def set_queries(self, features: QueryFeatures) -> None:
        """Track exactly `features` from the next frame on, every point from a zero state."""
        if not self._model_config.use_causal_conv:
            raise ValueError(
                f"{self.checkpoint.path}: the offline model {self.checkpoint.variant!r} tracks "
                "whole clips only (track_offline, robotap-track --mode offline); frame by frame "
                "needs a causal checkpoint (causal_*), or load it with variant='causal_...'")
        lowres, hires = self._unpack(features)
        n = len(lowres)
        self._bucket = self._bucket_for(n)
        self._count = n
        self._lowres = np.zeros((self._bucket, 256), np.float32)
        self._hires = np.zeros((self._bucket, 128), np.float32)
        self._lowres[:n], self._hires[:n] = lowres, hires
        self._query = QueryFeatureLevel(jnp.asarray(self._lowres), jnp.asarray(self._hires))
        self._state = model.init_online_state(self._model_config, self._bucket)

    def replace_queries(self, indices: Sequence[int], features: QueryFeatures) -> None:
        """Give points `indices` new query features (in order) and reset only their state."""
        if self._state is None:
            raise RuntimeError("replace_queries before set_queries")
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        lowres, hires = self._unpack(features)
        if len(idx) != len(lowres):
            raise ValueError(f"{len(idx)} indices for {len(lowres)} query features")
        if np.any((idx < 0) | (idx >= self._count)) or len(set(idx.tolist())) != len(idx):
            raise ValueError(f"indices must be distinct and in [0, {self._count}), got {idx.tolist()}")
        self._lowres[idx], self._hires[idx] = lowres, hires
        self._query = QueryFeatureLevel(jnp.asarray(self._lowres), jnp.asarray(self._hires))
        reset = np.zeros(self._bucket, bool)
        reset[idx] = True
        self._state = _jit_reset(self._state, jnp.asarray(reset))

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
        small = resize_to_model(frame)
        if self._state is None or self._query is None:
            raise RuntimeError("step before set_queries")
        tracks, vis, occ, expd, self._state = _jit_step(
            self._params, self._model_config, jnp.asarray(small), self._query, self._state
        )
        n = self._count
        h, w = frame.shape[:2]
        scale = np.array([w / MODEL_SIZE[1], h / MODEL_SIZE[0]], np.float32)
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
        frame = np.zeros((*MODEL_SIZE, 3), np.uint8)
        for b in buckets or self.config.buckets:
            query = QueryFeatureLevel(jnp.zeros((b, 256)), jnp.zeros((b, 128)))
            state = model.init_online_state(self._model_config, b)
            jax.block_until_ready(_jit_step(self._params, self._model_config, jnp.asarray(frame), query, state)[0])

    # -- helpers -------------------------------------------------------------------------------

    def _bucket_for(self, n: int) -> int:
        for b in self.config.buckets:
            if n <= b:
                return b
        raise ValueError(f"{n} query points exceed the largest bucket {self.config.buckets[-1]}")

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
