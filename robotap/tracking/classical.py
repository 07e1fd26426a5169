"""`classical` tracker: SIFT context voting + patch correlation + pyramidal Lucas-Kanade.

The weaker fallback for machines without a TAPIR checkpoint (and the default tracker of the
simulated demo). No weights, OpenCV only. It implements `robotap.tracking.protocol.Tracker`,
including cross-video queries: query features come from frames of one video (a demo) and are
found in another (the live stream).

How it works
- Query features (per point, from its query frame): the K nearest SIFT keypoints within
  `context_radius_px` (descriptor as uint8, offset to the point, scale, orientation) and a
  grey patch of radius 2 * `patch_radius_px` around the point.
- Acquisition (a point not yet found in this video, or lost): SIFT on the live frame; every
  ratio-test match of a context keypoint votes for the point at
  `kp_live + s * R(dtheta) * offset` (the similarity of the keypoint pair); the largest cluster
  of agreeing votes (>= `min_votes`) gives a location, scale and rotation; the query patch,
  warped by that similarity, is matched by normalised correlation in a small window (peak
  inside the window and clear of the second best, else rejected), then refined by LK against
  the warped patch (contrast-normalised, so lighting changes between videos do not bias it).
  Before that, a point is also looked for where it was in the query frame (accepted only at
  correlation >= `prior_min_ncc`): the query frame itself, or a static part of the scene.
- Tracking (every frame): pyramidal LK from the previous frame, forward and backward; a point
  stays visible if the forward-backward error is below `forward_backward_max_px` and its patch
  still correlates (>= `track_min_ncc`) with its reference patch, seen through the similarity
  (zoom, rotation) that its neighbours' motion has accumulated since the reference was taken.
  That check is what catches occluders, which LK alone follows. The same warped reference
  anchors an LK drift correction each frame. The reference is renewed only when the point
  still matches but less well (< `reference_renew_below_ncc`).
- Lost points: carried along by the median motion of visible neighbours; each frame their
  reference is searched near that guess (cheap); every `window_search_interval` frames the
  SIFT acquisition runs in one window of `roi_side_px` (bounded cost); points never found run
  it on the whole frame every `full_search_interval` frames, backing off to 8x while nothing
  turns up. Frames larger than `detect_max_side_px` are searched downscaled.

Offline mode (`track_offline`, used by `robotap-track --mode offline` and `robotap-eval
--mode offline`): each point starts at its exact query position in its query frame and is
tracked forward to the end and backward to the start, with the same loss/re-detection rules
(SIFT on the whole frame every frame, cached).

Visibility and logits: `step` returns visibility in [0.55, 0.98] for verified points (rising
with patch correlation) and in [0.02, 0.40] for lost ones, never near 0.5.
`logits_from_visibility` turns that into TAPIR-style logits: occlusion = log((1-v)/v) and
expected_dist = -12 (constant; this tracker has no separate uncertainty), so that TAPIR's rule
`(1-sigmoid(occ))(1-sigmoid(expd)) > 0.5` gives exactly `v > 0.5`.

Measured accuracy and cost: docs/classical_tracker.md.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import msgspec
import numpy as np

from robotap.arrays import pack, unpack
from robotap.tracking import classical_image as im
from robotap.tracking.classical_keypoints import load_keypoints, save_keypoints
from robotap.tracking.classical_points import PointSet
from robotap.tracking.config_classical import ClassicalTrackerConfig
from robotap.tracking.protocol import QueryFeatures

BACKEND_NAME = "classical"
EXPECTED_DIST_LOGIT = -12.0  # sigmoid(-12) = 6e-6: visibility is carried by occlusion alone


def logits_from_visibility(visibility: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """TAPIR-style (occlusion_logits, expected_dist_logits), float32, same shape as `visibility`.

    occlusion = log((1 - v) / v) with v clipped to [1e-4, 1 - 1e-4]; expected_dist = -12.
    `robotap.algorithms.tapvid_metrics.visible_from_logits` of the result equals `v > 0.5` for
    every v this tracker emits (none lies in (0.40, 0.55)).
    """
    v = np.clip(np.asarray(visibility, dtype=np.float64), 1e-4, 1 - 1e-4)
    occlusion = np.log((1.0 - v) / v).astype(np.float32)
    return occlusion, np.full(occlusion.shape, EXPECTED_DIST_LOGIT, np.float32)


class ClassicalTracker:
    """The `classical` backend (see the module docstring). Not thread-safe; one live stream."""

    name = BACKEND_NAME

    def __init__(self, config: ClassicalTrackerConfig | None = None) -> None:
        self.config = config or ClassicalTrackerConfig()
        self._sift = cv2.SIFT_create(nfeatures=self.config.sift_max_features)
        self._features: QueryFeatures | None = None
        self._state: PointSet | None = None

    def __getstate__(self) -> dict:
        # What a worker process needs to track a video as this tracker would: its config
        # (the SIFT detector is rebuilt from it; a live stream's state does not travel).
        return {"config": self.config}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["config"])

    def prepare_worker_process(self) -> None:
        """Called once in each worker process of a multi-process dense tracking: the workers
        take one CPU each already, so OpenCV's own thread pool goes down to one thread (a
        pool on every CPU in every worker has more threads than CPUs). The tracks do not
        depend on OpenCV's thread count."""
        cv2.setNumThreads(1)

    # -- Tracker protocol ----------------------------------------------------------------------

    def fingerprint(self) -> str:
        digest = hashlib.sha256(msgspec.json.encode(self.config)).hexdigest()[:16]
        return f"{BACKEND_NAME}-v1-{digest}"

    def query_features(self, frames: np.ndarray, queries: np.ndarray) -> QueryFeatures:
        """frames [T, H, W, 3] uint8 RGB; queries [N, 3] (t, y, x) raster pixels of `frames`."""
        frames = _check_frames(frames)
        queries = _check_queries(queries, frames.shape[0])
        cfg = self.config
        n, k, r2 = queries.shape[0], cfg.context_keypoints, 2 * cfg.patch_radius_px
        t_index = np.round(queries[:, 0]).astype(np.int64)
        xy = queries[:, [2, 1]].astype(np.float32) - 0.5  # raster -> OpenCV pixel-centre coords
        # OpenCV's SIFT values are whole numbers in 0..255: uint8 keeps them exactly at a
        # quarter of the size (the features travel in motion plans).
        descriptors = np.zeros((n, k, 128), np.uint8)
        offsets = np.zeros((n, k, 2), np.float32)
        sizes = np.ones((n, k), np.float32)
        angles = np.zeros((n, k), np.float32)
        valid = np.zeros((n, k), bool)
        patches = np.zeros((n, 2 * r2 + 1, 2 * r2 + 1), np.float32)
        for t in np.unique(t_index):
            gray = im.gray(frames[t])
            kp_xy, kp_size, kp_angle, kp_desc = self._detect(gray)
            for i in np.flatnonzero(t_index == t):
                patches[i] = im.patch(gray, xy[i], r2)
                if kp_xy.shape[0] == 0:
                    continue
                dist = np.linalg.norm(kp_xy - xy[i], axis=1)
                near = np.flatnonzero(dist <= cfg.context_radius_px)
                near = near[np.argsort(dist[near])][:k]
                m = near.shape[0]
                descriptors[i, :m] = np.clip(np.round(kp_desc[near]), 0, 255)
                offsets[i, :m] = xy[i] - kp_xy[near]
                sizes[i, :m] = kp_size[near]
                angles[i, :m] = kp_angle[near]
                valid[i, :m] = True
        h, w = frames.shape[1:3]
        arrays = {
            "query_xy": xy + 0.5,
            "frame_hw": np.tile(np.array([h, w], np.float32), (n, 1)),
            "context_descriptors": descriptors,
            "context_offsets": offsets,
            "context_sizes": sizes,
            "context_angles": angles,
            "context_valid": valid,
            "patches": patches,
        }
        return QueryFeatures(backend=BACKEND_NAME, fingerprint=self.fingerprint(), count=n,
                             arrays={name: pack(a) for name, a in arrays.items()})

    def set_queries(self, features: QueryFeatures) -> None:
        self._features = self._check_features(features)
        self._state = None

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """frame [H, W, 3] uint8 RGB -> points [N, 2] (x, y) raster px, visibility [N] in [0, 1]."""
        if self._features is None:
            raise RuntimeError("classical tracker: set_queries() must be called before step()")
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[-1] != 3 or frame.dtype != np.uint8:
            raise ValueError(f"frame must be uint8 [H, W, 3], got {frame.dtype} {frame.shape}")
        if self._state is None:
            self._state = PointSet.from_features(self._features, self.config, frame.shape[:2],
                                                  self._detect)
        self._state.advance(im.gray(frame))
        return self._state.raster_points(), self._state.visibility()

    def step_logits(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Like `step`, with TAPIR-style logits: points [N, 2], occlusion [N], expected_dist [N]."""
        points, visibility = self.step(frame)
        occlusion, expected_dist = logits_from_visibility(visibility)
        return points, occlusion, expected_dist

    # -- Offline -------------------------------------------------------------------------------

    def track_offline(
        self, frames: np.ndarray, queries: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Track queries of the same video, forward and backward from each query frame.

        frames [T, H, W, 3] uint8; queries [N, 3] (t, y, x) raster pixels.
        Returns tracks [N, T, 2] (x, y) raster px, occlusion_logits [N, T],
        expected_dist_logits [N, T] (see `logits_from_visibility`).
        """
        frames = _check_frames(frames)
        queries = _check_queries(queries, frames.shape[0])
        features = self._check_features(self.query_features(frames, queries))
        t_query = np.round(queries[:, 0]).astype(np.int64)
        # Every point starts at its query; lost points are searched in the whole frame (its
        # keypoints are computed once per frame anyway).
        tracks, visibility = self._track_both_ways(
            frames, features, t_query, np.ones(len(t_query), bool), windowed=False)
        occlusion, expected_dist = logits_from_visibility(visibility)
        return tracks, occlusion, expected_dist

    def track_video(self, frames: np.ndarray, features: QueryFeatures, start_frames: np.ndarray,
                    exact: np.ndarray, acquire_frames: int = 6, *, keypoints: Path | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Track query features through a whole recorded video, forward and backward from a
        start frame per point (dense demo tracking: a plan's targets come from this).

        frames [T, H, W, 3] uint8; features: N query features (from this video or another);
        start_frames [N] int: where each point's tracking begins in this video; exact [N] bool:
        the point is at its query position in its start frame (the query's own video and
        frame), else it is looked for there by the context vote, and in the next
        `acquire_frames` frames of each direction until found.
        keypoints: a file that keeps this video's SIFT keypoints between calls
        (`classical_keypoints`): read if it exists, written when this call detected more.
        The tracks are the same with or without it.
        Returns tracks [N, T, 2] (x, y) raster px, visibility [N, T] in [0, 1].

        Online tracking from frame 0 must find a point queried on a close-up in frames where its
        object is a few pixels wide; starting where the other video is at the same phase of the
        task (same scale, same view) turns that into a short, reliable search.
        """
        frames = _check_frames(frames)
        features = self._check_features(features)
        t_count = frames.shape[0]
        start = np.clip(np.asarray(start_frames, np.int64), 0, t_count - 1)
        exact = np.asarray(exact, bool)
        if start.shape != (features.count,) or exact.shape != (features.count,):
            raise ValueError(f"start_frames {start.shape} and exact {exact.shape} must both be "
                             f"({features.count},)")
        detections = load_keypoints(keypoints, t_count) if keypoints is not None else {}
        stored = len(detections)
        out = self._track_both_ways(frames, features, start, exact, acquire_frames,
                                    detections=detections)
        if keypoints is not None and len(detections) > stored:
            save_keypoints(keypoints, detections)
        return out

    def _track_both_ways(self, frames: np.ndarray, features: QueryFeatures, start: np.ndarray,
                         exact: np.ndarray, acquire_frames: int = 6, windowed: bool = True,
                         detections: dict[int, tuple[np.ndarray, ...]] | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
        """`track_video` without the checks; `windowed` False searches lost points in the
        whole frame every frame (offline mode) instead of one window at a time.
        detections: frame -> its SIFT keypoints, used where present and filled in."""
        t_count = frames.shape[0]
        tracks = np.zeros((features.count, t_count, 2), np.float32)
        visibility = np.zeros((features.count, t_count), np.float32)
        grays = [im.gray(f) for f in frames]
        detect_at = self._frame_detectors(grays, {} if detections is None else detections)

        for direction in (1, -1):
            order = range(t_count) if direction == 1 else range(t_count - 1, -1, -1)
            state = PointSet.from_features(features, self.config, frames.shape[1:3], None)
            state.active[:] = False
            state.windowed = windowed
            for t in order:
                state.detect = detect_at(t)
                born = start == t
                state.advance(grays[t], start=born & exact)
                state.active[born] = True
                # Points born here without a position: the context vote on the whole frame,
                # now and for a few frames on (the phase alignment is approximate).
                since = (t - start) * direction
                seek = np.flatnonzero(state.active & ~state.acquired & ~exact
                                      & (since >= 0) & (since <= acquire_frames))
                if seek.size:
                    state._global_search(grays[t], seek, None)
                take = (since >= 0) if direction == 1 else (since > 0)
                tracks[take, t] = state.raster_points()[take]
                visibility[take, t] = state.visibility()[take]
        return tracks, visibility

    # -- Internals -----------------------------------------------------------------------------

    def _frame_detectors(self, grays: list[np.ndarray],
                         detections: dict[int, tuple[np.ndarray, ...]]):
        """For a recorded video: `detectors(t)` is frame t's detector, its SIFT run once and
        kept in `detections` (both directions of a pass, and every search in the frame,
        share it)."""

        def detectors(t: int):
            def detect(_gray_unused: np.ndarray, roi: tuple[int, int, int, int] | None = None):
                if t not in detections:
                    detections[t] = self._detect(grays[t])
                return im.keypoints_in(detections[t], roi)
            return detect
        return detectors

    def _detect(self, gray: np.ndarray, roi: tuple[int, int, int, int] | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """SIFT keypoints of `gray` (within roi = (x0, y0, x1, y1) if given): xy [M, 2] (OpenCV
        coords of `gray`), size [M], angle [M] deg, desc [M, 128]."""
        # SIFT dominates the cost of a global search (~4x per doubling of width); large frames
        # are searched at reduced size, query and live frames alike, and mapped back.
        factor = min(1.0, self.config.detect_max_side_px / max(gray.shape))
        x0, y0, x1, y1 = roi if roi is not None else (0, 0, gray.shape[1], gray.shape[0])
        crop = gray[y0:y1, x0:x1]
        small = crop if factor == 1.0 else cv2.resize(
            crop, (max(1, round(crop.shape[1] * factor)), max(1, round(crop.shape[0] * factor))),
            interpolation=cv2.INTER_AREA)
        keypoints, desc = self._sift.detectAndCompute(small, None)
        if not keypoints or desc is None:
            return im.no_keypoints()
        sx, sy = crop.shape[1] / small.shape[1], crop.shape[0] / small.shape[0]
        xy = (np.array([kp.pt for kp in keypoints], np.float32) + 0.5) * [sx, sy] - 0.5 + [x0, y0]
        size = np.array([kp.size for kp in keypoints], np.float32) * sx
        angle = np.array([kp.angle for kp in keypoints], np.float32)
        return xy, size, angle, desc.astype(np.float32)

    def _check_features(self, features: QueryFeatures) -> QueryFeatures:
        if features.backend != BACKEND_NAME:
            raise ValueError(f"query features are for backend {features.backend!r}, not {BACKEND_NAME!r}")
        if features.fingerprint != self.fingerprint():
            raise ValueError(
                f"query features were made with {features.fingerprint!r}; this tracker is "
                f"{self.fingerprint()!r} (different settings): recompute them"
            )
        r2 = 2 * self.config.patch_radius_px
        k = self.config.context_keypoints
        n = features.count
        expected = {
            "query_xy": ((n, 2), "float32"), "frame_hw": ((n, 2), "float32"),
            "context_descriptors": ((n, k, 128), "uint8"),
            "context_offsets": ((n, k, 2), "float32"), "context_sizes": ((n, k), "float32"),
            "context_angles": ((n, k), "float32"), "context_valid": ((n, k), "bool"),
            "patches": ((n, 2 * r2 + 1, 2 * r2 + 1), "float32"),
        }
        for name, (shape, dtype) in expected.items():
            if name not in features.arrays:
                raise ValueError(f"query features: missing array {name!r}")
            a = unpack(features.arrays[name], what=f"query features.{name}")
            if a.shape != shape or a.dtype != dtype:
                raise ValueError(f"query features.{name}: {a.dtype} {a.shape}, expected {dtype} {shape}")
        return features


def _check_frames(frames: np.ndarray) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 [T, H, W, 3], got {frames.dtype} {frames.shape}")
    return frames


def _check_queries(queries: np.ndarray, num_frames: int) -> np.ndarray:
    queries = np.asarray(queries, dtype=np.float32)
    if queries.ndim != 2 or queries.shape[1] != 3:
        raise ValueError(f"queries must be [N, 3] (t, y, x), got shape {queries.shape}")
    t = np.round(queries[:, 0])
    bad = np.flatnonzero((t < 0) | (t >= num_frames) | ~np.isfinite(queries).all(axis=1))
    if bad.size:
        raise ValueError(f"queries[{bad[0]}] = {queries[bad[0]].tolist()}: frame index outside "
                         f"[0, {num_frames - 1}] or not finite")
    return queries
