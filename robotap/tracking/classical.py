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

Measured (2026-12-13, 2-core CPU shared with other jobs, so times are upper bounds), TAP-Vid
metrics x100 at 256x256 scale, query mode first:

| case                                                        |   AJ | <d_avg |   OA |
| ----------------------------------------------------------- | ---- | ------ | ---- |
| generated plane, same video, offline (5 videos, 32 frames)  | 92.4 |   97.2 | 97.3 |
| generated plane, same video, online                         | 91.8 |   96.8 | 96.3 |
| generated plane, queries from another video, online         | 93.8 |   97.8 | 96.3 |
| the same three at twice the motion (6 px, 1 deg, 1 %/frame) | 91.5 / 89.9 / 88.2 | 97.4 / 95.6 / 94.3 | 96.8 / 95.9 / 95.7 |
| 640x480 plane, 128 queries from another video, online       | 90.6 |        |      |
| sim wrist camera (320x240, pick_place / stack, whole episode, |      |        |      |
|   queries on frame 0), points on objects, same episode      | 40.4 / 28.7 | 63.8 / 50.3 | 75.5 / 64.5 |
|   points on objects, queries from another episode           | 42.0 / 24.6 | 60.2 / 47.8 | 70.0 / 60.2 |
|   all points (mostly low-texture table), same episode       | 26.4 / 15.6 | 37.1 / 28.1 | 75.1 / 69.6 |

Generated plane: `robotap.tracking.video_io.synthetic_plane_video` (a textured plane under
smooth homographies, a solid occluder bar sweeping across, exact tracks; the cross-video demo
has other motion, gain 0.8 and noise 3). Same-video figures of this kind come from
`write_tapvid_pickle` + `robotap-eval --backend classical [--mode offline]`. The sim rows
(scripted episodes of the sim as of this date, 64 random query pixels, ground truth from
`robotap.sim.ground_truth`) show where it breaks: scale changes of several times as the wrist
camera descends, low-texture surfaces, the gripper covering the object. (For scale only, not
a comparison on the same data: the RoboTAP paper reports online TAPIR at AJ 59.1 on its real
robot dataset.)

Cost per online step, 640x480, 128 points (machine load about 9 on 2 cores): median 12.8 ms
of process CPU (25.8 ms wall), p90 19.7 ms CPU (41.5 ms wall); the first step after
`set_queries` (SIFT on the whole frame, matching all queries) about 0.37 s wall; a whole-frame
search for never-found queries 60-80 ms, at most every 5 frames, backing off to every 40.
"""

from __future__ import annotations

import hashlib

import cv2
import msgspec
import numpy as np

from robotap.arrays import pack, unpack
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
        self._state: _PointSet | None = None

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
            gray = _gray(frames[t])
            kp_xy, kp_size, kp_angle, kp_desc = self._detect(gray)
            for i in np.flatnonzero(t_index == t):
                patches[i] = _patch(gray, xy[i], r2)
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
            self._state = _PointSet.from_features(self._features, self.config, frame.shape[:2],
                                                  self._detect)
        self._state.advance(_gray(frame))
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
                    exact: np.ndarray, acquire_frames: int = 6
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Track query features through a whole recorded video, forward and backward from a
        start frame per point (dense demo tracking: a plan's targets come from this).

        frames [T, H, W, 3] uint8; features: N query features (from this video or another);
        start_frames [N] int: where each point's tracking begins in this video; exact [N] bool:
        the point is at its query position in its start frame (the query's own video and
        frame), else it is looked for there by the context vote, and in the next
        `acquire_frames` frames of each direction until found.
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
        return self._track_both_ways(frames, features, start, exact, acquire_frames)

    def _track_both_ways(self, frames: np.ndarray, features: QueryFeatures, start: np.ndarray,
                         exact: np.ndarray, acquire_frames: int = 6, windowed: bool = True
                         ) -> tuple[np.ndarray, np.ndarray]:
        """`track_video` without the checks; `windowed` False searches lost points in the
        whole frame every frame (offline mode) instead of one window at a time."""
        t_count = frames.shape[0]
        tracks = np.zeros((features.count, t_count, 2), np.float32)
        visibility = np.zeros((features.count, t_count), np.float32)
        grays = [_gray(f) for f in frames]
        detect_at = self._frame_detectors(grays)

        for direction in (1, -1):
            order = range(t_count) if direction == 1 else range(t_count - 1, -1, -1)
            state = _PointSet.from_features(features, self.config, frames.shape[1:3], None)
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

    def _frame_detectors(self, grays: list[np.ndarray]):
        """For a recorded video: `detectors(t)` is frame t's detector, its SIFT run once and
        kept (both directions of a pass, and every search in the frame, share it)."""
        detections: dict[int, tuple[np.ndarray, ...]] = {}

        def detectors(t: int):
            def detect(_gray_unused: np.ndarray, roi: tuple[int, int, int, int] | None = None):
                if t not in detections:
                    detections[t] = self._detect(grays[t])
                return _keypoints_in(detections[t], roi)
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
            return _no_keypoints()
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


class _PointSet:
    """Per-point online state. Positions in OpenCV pixel-centre coordinates (raster - 0.5)."""

    def __init__(self, features: dict[str, np.ndarray], config: ClassicalTrackerConfig,
                 frame_hw: tuple[int, int], detect) -> None:
        self.cfg = config
        self.f = features
        self.detect = detect
        n = features["query_xy"].shape[0]
        scale = np.array([frame_hw[1], frame_hw[0]], np.float32) / features["frame_hw"][:, ::-1]
        # Before anything is found, the best guess is where the point was in the query frame.
        self.xy = (features["query_xy"] * scale - 0.5).astype(np.float32)
        self.visible = np.zeros(n, bool)
        # Found in *this* video at least once: until then the query frame's position and patch
        # are no evidence (another video), so only the global search may place the point.
        self.acquired = np.zeros(n, bool)
        self.ncc = np.zeros(n, np.float32)
        r = config.patch_radius_px
        self.reference_big = features["patches"].copy()  # [N, 4r+1, 4r+1], for drift correction
        self.reference = _patch_stack(self.reference_big, r)  # [N, 2r+1, 2r+1], for NCC
        # [N, 2, 2]: how the reference patch maps into the current frame (the similarity the
        # neighbours' motion accumulates since the reference was taken: zoom, rotation).
        self.warp = np.tile(np.eye(2, dtype=np.float32), (n, 1, 1))
        self.active = np.ones(n, bool)
        self.prev_gray: np.ndarray | None = None
        self.windowed = True
        self.frames_since_window = config.window_search_interval
        self.full_interval = config.full_search_interval
        self.last_searched = np.zeros(n, np.int64)
        self.search_count = 0
        self.frames_since_full = config.full_search_interval  # search at once

    @classmethod
    def from_features(cls, features: QueryFeatures, config: ClassicalTrackerConfig,
                      frame_hw: tuple[int, int], detect) -> _PointSet:
        arrays = {k: unpack(v, what=f"query features.{k}") for k, v in features.arrays.items()}
        return cls(arrays, config, frame_hw, detect)

    def raster_points(self) -> np.ndarray:
        return (self.xy + 0.5).astype(np.float32)

    def visibility(self) -> np.ndarray:
        cfg = self.cfg
        quality = np.clip((self.ncc - cfg.track_min_ncc) / max(1e-6, 1.0 - cfg.track_min_ncc), 0, 1)
        lost = 0.02 + 0.38 * np.clip(self.ncc, 0.0, 1.0)
        return np.where(self.visible, 0.55 + 0.43 * quality, lost).astype(np.float32)

    def advance(self, gray: np.ndarray, start: np.ndarray | None = None) -> None:
        """Move the state to frame `gray`. `start`: points that begin here at their query
        position (offline mode), verified by definition."""
        cfg = self.cfg
        h, w = gray.shape
        r = cfg.patch_radius_px
        if self.prev_gray is not None and self.prev_gray.shape != gray.shape:
            raise ValueError(f"frame size changed from {self.prev_gray.shape} to {gray.shape}")
        motion = np.zeros_like(self.xy)
        moved = np.zeros(self.xy.shape[0], bool)
        tracked = np.flatnonzero(self.visible & self.active)
        if self.prev_gray is not None and tracked.size:
            p0 = self.xy[tracked].reshape(-1, 1, 2)
            lk = dict(winSize=(cfg.lk_window_px, cfg.lk_window_px), maxLevel=cfg.lk_levels,
                      criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 0.001))
            p1, st1, _ = cv2.calcOpticalFlowPyrLK(self.prev_gray, gray, p0, None, **lk)
            p0b, st2, _ = cv2.calcOpticalFlowPyrLK(gray, self.prev_gray, p1, None, **lk)
            p1 = p1.reshape(-1, 2)
            fb = np.linalg.norm(p0b.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
            # Visible up to the image's edge (TAP-Vid's ground truth is), i.e. the pixel
            # centres' range widened by half a pixel.
            inside = ((p1[:, 0] >= -0.5) & (p1[:, 0] < w - 0.5)
                      & (p1[:, 1] >= -0.5) & (p1[:, 1] < h - 0.5))
            ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < cfg.forward_backward_max_px) & inside
            good = tracked[ok]
            motion[good] = p1[ok] - self.xy[good]
            moved[good] = True
            self.xy[good] = p1[ok]
            # A point LK gives up on is not moved by LK: where it went is usually the occluder's
            # motion. It follows its visible neighbours instead (below).
            self.visible[tracked[~ok]] = False
            if good.size:
                self.warp[good] = _similarity_steps(p0.reshape(-1, 2)[ok], p1[ok],
                                                    cfg.neighbour_radius_px) @ self.warp[good]
            if good.size and cfg.drift_correction:
                self._correct_drift(gray, good)
            if good.size:
                self.ncc[good] = _ncc(_warped_patches(gray, self.xy[good], self.warp[good], r),
                                      self.reference[good])
                # Near the edge the patch is partly replicated border and cannot correlate;
                # there the forward-backward check alone decides.
                p = self.xy[good]
                interior = ((p[:, 0] >= r) & (p[:, 0] < w - 1 - r)
                            & (p[:, 1] >= r) & (p[:, 1] < h - 1 - r))
                drifted = good[(self.ncc[good] < cfg.track_min_ncc) & interior]
                self.visible[drifted] = False
                # Appearance also changes in ways the similarity does not explain (perspective,
                # lighting): a point that still looks like its reference, but less so, takes
                # its current look as the new reference. A sudden change (an occluder) fails
                # the check above instead. Renewing only then keeps the reference an anchor
                # against frame-to-frame drift.
                renew = good[(self.ncc[good] < cfg.reference_renew_below_ncc) & interior
                             & (self.ncc[good] >= cfg.track_min_ncc)]
                self._renew_reference(gray, renew)

        if start is not None and start.any():
            idx = np.flatnonzero(start)
            self.xy[idx] = self.f["query_xy"][idx] - 0.5
            self.reference_big[idx] = self.f["patches"][idx]
            self.reference[idx] = _patch_stack(self.f["patches"][idx], cfg.patch_radius_px)
            self.warp[idx] = np.eye(2, dtype=np.float32)
            self.visible[idx] = True
            self.acquired[idx] = True
            self.ncc[idx] = 1.0
            self.active[idx] = True

        lost = np.flatnonzero(self.active & ~self.visible & ~moved)
        if lost.size and moved.any() and self.prev_gray is not None:
            self._carry_with_neighbours(lost, motion, moved)
        lost = np.flatnonzero(self.active & ~self.visible & self.acquired)
        if lost.size:
            self._local_search(gray, lost)
        never = np.flatnonzero(self.active & ~self.acquired)
        if never.size:
            self._prior_search(gray, never)
        self._schedule_global_search(gray)
        self.prev_gray = gray

    def _schedule_global_search(self, gray: np.ndarray) -> None:
        """Ration the SIFT search, the one expensive step.

        Lost points that were found before: every `window_search_interval` frames, one window
        of `roi_side_px` around the guess of the one searched longest ago, serving every lost
        point whose context lies inside (bounded cost per frame); points whose guess has left
        the image are skipped. Points never found: the whole frame, every
        `full_search_interval` frames, the interval doubling (up to 8x) while none of them
        turns up (queries that are not in view). Offline (`windowed` False, keypoints cached
        per frame) every lost point is searched in the whole frame every frame.
        """
        cfg = self.cfg
        self.frames_since_window += 1
        self.frames_since_full += 1
        lost = self.active & ~self.visible
        if self.detect is None or not lost.any():
            return
        h, w = gray.shape
        pad = cfg.context_radius_px + cfg.local_search_radius_px + cfg.patch_radius_px
        x, y = self.xy[:, 0], self.xy[:, 1]
        in_view = (x > -pad / 2) & (x < w + pad / 2) & (y > -pad / 2) & (y < h + pad / 2)
        never_found = lost & ~self.acquired
        if never_found.any() and self.frames_since_full >= self.full_interval:
            self.frames_since_full = 0
            before = self.acquired.sum()
            self._global_search(gray, np.flatnonzero(lost & (in_view | ~self.acquired)), None)
            found_new = self.acquired.sum() > before
            self.full_interval = (cfg.full_search_interval if found_new
                                  else min(2 * self.full_interval, 8 * cfg.full_search_interval))
            return
        again = np.flatnonzero(lost & self.acquired & in_view)
        if again.size == 0 or self.frames_since_window < cfg.window_search_interval:
            return
        self.frames_since_window = 0
        if not self.windowed:
            self._global_search(gray, again, None)
            return
        centre = self.xy[again[np.argmin(self.last_searched[again])]]
        half = max(cfg.roi_side_px / 2, pad)
        x0, y0 = int(max(0, centre[0] - half)), int(max(0, centre[1] - half))
        x1, y1 = int(min(w, centre[0] + half + 1)), int(min(h, centre[1] + half + 1))
        inner = cfg.context_radius_px
        served = again[(x[again] >= x0 + inner) & (x[again] < x1 - inner)
                       & (y[again] >= y0 + inner) & (y[again] < y1 - inner)]
        if served.size == 0:
            served = again[np.argmin(self.last_searched[again])][None]
        self.search_count += 1
        self.last_searched[served] = self.search_count
        if x1 - x0 > 2 * cfg.patch_radius_px and y1 - y0 > 2 * cfg.patch_radius_px:
            self._global_search(gray, served, (x0, y0, x1, y1))

    def _correct_drift(self, gray: np.ndarray, idx: np.ndarray) -> None:
        """Re-align points with the patch they had when acquired (frame-to-frame LK drifts)."""
        shift, ok = _lk_align(gray, self.reference_big[idx], self.xy[idx],
                              self.cfg.patch_radius_px, self.cfg.drift_correction_max_px,
                              self.warp[idx])
        self.xy[idx[ok]] += shift[ok]

    def _renew_reference(self, gray: np.ndarray, idx: np.ndarray) -> None:
        """The current look of points `idx` becomes their reference (warp back to identity)."""
        if idx.size == 0:
            return
        r = self.cfg.patch_radius_px
        self.reference_big[idx] = _patches(gray, self.xy[idx], 2 * r)
        self.reference[idx] = _patch_stack(self.reference_big[idx], r)
        self.warp[idx] = np.eye(2, dtype=np.float32)

    def _carry_with_neighbours(self, lost: np.ndarray, motion: np.ndarray, moved: np.ndarray) -> None:
        """Lost points follow the median motion of moving points within `neighbour_radius_px`."""
        src = np.flatnonzero(moved & self.visible)
        if src.size == 0:
            return
        d = np.linalg.norm(self.xy[lost, None, :] - self.xy[None, src, :], axis=-1)
        near = d < self.cfg.neighbour_radius_px  # [L, S]
        has = near.any(axis=1)
        if not has.any():
            return
        candidates = np.where(near[has, :, None], motion[src][None], np.nan)  # [L', S, 2]
        self.xy[lost[has]] += np.nanmedian(candidates, axis=1).astype(np.float32)

    def _local_search(self, gray: np.ndarray, lost: np.ndarray) -> None:
        """Find each lost point's acquisition patch near its current guess."""
        cfg = self.cfg
        for i in lost:
            template = self.reference[i]
            if not np.allclose(self.warp[i], np.eye(2), atol=1e-3):
                template = _warp_patch(self.reference_big[i], 1.0, 0.0, cfg.patch_radius_px,
                                       2 * cfg.patch_radius_px, self.warp[i])
            found = _match_template(gray, template, self.xy[i], cfg.local_search_radius_px)
            if found is None:
                continue
            xy, score = found
            self.ncc[i] = score
            if score >= cfg.reacquire_min_ncc:
                shift, ok = _lk_align(gray, self.reference_big[i][None], xy[None],
                                      cfg.patch_radius_px, 2.0, self.warp[i][None])
                self.xy[i] = xy + shift[0] if ok[0] else xy
                self.visible[i] = True

    def _prior_search(self, gray: np.ndarray, idx: np.ndarray) -> None:
        """Points never found yet, looked for where they were in the query frame.

        Same camera, same place (the query frame itself, or a static part of a demo scene):
        found at once even where too few keypoints surround it for the context vote. Only a
        near-perfect, unambiguous correlation counts, since another video's position is no
        evidence by itself.
        """
        cfg = self.cfg
        for i in idx:
            found = _match_template(gray, self.reference[i], self.xy[i], cfg.local_search_radius_px)
            if found is None or found[1] < cfg.prior_min_ncc:
                continue
            xy = found[0]
            shift, ok = _lk_align(gray, self.reference_big[i][None], xy[None],
                                  cfg.patch_radius_px, 2.0)
            self.xy[i] = xy + shift[0] if ok[0] else xy
            self.visible[i] = True
            self.acquired[i] = True
            self.ncc[i] = found[1]
            self._renew_reference(gray, np.array([i]))

    def _global_search(self, gray: np.ndarray, lost: np.ndarray,
                       roi: tuple[int, int, int, int] | None) -> None:
        """Acquisition by SIFT context voting (module docstring) for the points in `lost`,
        with keypoints from `roi` (x0, y0, x1, y1) or the whole frame."""
        cfg = self.cfg
        if lost.size == 0:
            return
        kp_xy, kp_size, kp_angle, kp_desc = self.detect(gray, roi)
        if kp_xy.shape[0] < 2:
            return
        valid = self.f["context_valid"][lost]
        point_of, slot_of = np.nonzero(valid)
        if point_of.size == 0:
            return
        query_desc = self.f["context_descriptors"][lost][point_of, slot_of].astype(np.float32)
        matches = cv2.BFMatcher(cv2.NORM_L2).knnMatch(query_desc, kp_desc, k=2)
        rows, cols = [], []
        for row, pair in enumerate(matches):
            if len(pair) == 2 and pair[0].distance < cfg.ratio_test * pair[1].distance:
                rows.append(row)
                cols.append(pair[0].trainIdx)
        if not rows:
            return
        rows_a, cols_a = np.array(rows), np.array(cols)
        pts, slots = point_of[rows_a], slot_of[rows_a]
        scale = kp_size[cols_a] / self.f["context_sizes"][lost][pts, slots]
        dtheta = np.deg2rad(kp_angle[cols_a] - self.f["context_angles"][lost][pts, slots])
        off = self.f["context_offsets"][lost][pts, slots]
        c, s = np.cos(dtheta), np.sin(dtheta)
        votes = kp_xy[cols_a] + scale[:, None] * np.stack(
            [c * off[:, 0] - s * off[:, 1], s * off[:, 0] + c * off[:, 1]], axis=-1)
        h, w = gray.shape
        r2 = 2 * cfg.patch_radius_px
        for p in np.unique(pts):
            mine = np.flatnonzero(pts == p)
            if mine.size < cfg.min_votes:
                continue
            v = votes[mine]
            close = np.linalg.norm(v[:, None] - v[None], axis=-1) < cfg.vote_tolerance_px
            support = close.sum(axis=1)
            best = int(np.argmax(support))
            if support[best] < cfg.min_votes:
                continue
            inl = mine[close[best]]
            guess = np.median(votes[inl], axis=0)
            if not (0 <= guess[0] < w and 0 <= guess[1] < h):
                continue
            sim_scale = float(np.median(scale[inl]))
            sim_angle = float(np.angle(np.mean(np.exp(1j * dtheta[inl]))))
            i = lost[p]
            template = _warp_patch(self.f["patches"][i], sim_scale, sim_angle, cfg.patch_radius_px, r2)
            found = _match_template(gray, template, guess, cfg.acquire_search_radius_px)
            if found is None:
                continue
            xy, score = found
            if score >= cfg.acquire_min_ncc:
                # Correlation peaks of smooth patches are broad; LK against the warped query
                # patch puts the point to a fraction of a pixel.
                big = _warp_patch(self.f["patches"][i], sim_scale, sim_angle, r2, r2)
                shift, ok = _lk_align(gray, big[None], xy[None], cfg.patch_radius_px, 2.0)
                if ok[0]:
                    xy = xy + shift[0]
                self.xy[i] = xy
                self.visible[i] = True
                self.acquired[i] = True
                # From now on the point must look like it looks in *this* video.
                self._renew_reference(gray, np.array([i]))
                self.ncc[i] = 1.0


# -- Image helpers (OpenCV pixel-centre coordinates) --------------------------------------------


def _lk_align(gray: np.ndarray, references: np.ndarray, xy: np.ndarray, radius: int,
              max_shift: float, warps: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Where each reference patch [n, B, B] (centred on its point) lies near `xy` [n, 2].

    One LK call on two tall images, the reference patches stacked and the patches of `gray`
    around `xy` stacked (sampled through `warps` [n, 2, 2], reference -> image, if given); the
    flow at each tile centre is the correction. Returns shift [n, 2] in image pixels and
    ok [n] (converged and shorter than `max_shift`).
    """
    n, big = references.shape[0], references.shape[1]
    centre = big // 2
    # Each tile normalised to the same mean and contrast: LK minimises squared differences, so
    # a gain change between videos (other lighting) would otherwise bias the shift.
    ref = _normalised_tiles(np.asarray(references, np.float32)).reshape(-1, big)
    if warps is None:
        tiles = np.stack([cv2.getRectSubPix(gray, (big, big), (float(x), float(y)),
                                            patchType=cv2.CV_32F) for x, y in xy])
    else:
        tiles = _warped_patches(gray, xy, warps, centre)
    cur = _normalised_tiles(tiles).reshape(-1, big)
    centres = np.stack([np.full(n, centre, np.float32),
                        centre + big * np.arange(n, dtype=np.float32)], axis=-1)
    win = 2 * radius - 1
    found, status, _ = cv2.calcOpticalFlowPyrLK(
        ref, cur, centres.reshape(-1, 1, 2), None, winSize=(win, win), maxLevel=0,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.001))
    shift = found.reshape(-1, 2) - centres
    if warps is not None:
        shift = np.einsum("nij,nj->ni", warps, shift)
    ok = (status.ravel() == 1) & (np.linalg.norm(shift, axis=1) < max_shift)
    return shift, ok


def _warped_patches(gray: np.ndarray, xy: np.ndarray, warps: np.ndarray, radius: int) -> np.ndarray:
    """Patches [n, 2r+1, 2r+1] float32 of `gray` around `xy` [n, 2], sampled through `warps`
    [n, 2, 2] (patch offset -> image offset), so they line up with the reference patches."""
    size = 2 * radius + 1
    out = np.empty((len(xy), size, size), np.float32)
    centre = np.array([radius, radius], np.float64)
    m = np.zeros((2, 3))
    for k, (p, a) in enumerate(zip(xy, warps, strict=True)):
        m[:, :2] = a
        m[:, 2] = p - a @ centre
        out[k] = cv2.warpAffine(gray, m, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_REPLICATE).astype(np.float32)
    return out


def _similarity_steps(before: np.ndarray, after: np.ndarray, radius: float) -> np.ndarray:
    """Per point, the 2x2 similarity (zoom, rotation) that best maps the positions of its
    neighbours within `radius` from `before` [n, 2] to `after` [n, 2] (least squares about
    their centroid). Identity where fewer than 4 neighbours, too little spread, or an
    implausible step (scale outside 0.8..1.25)."""
    n = before.shape[0]
    eye = np.tile(np.eye(2, dtype=np.float32), (n, 1, 1))
    if n < 4:
        return eye
    near = np.linalg.norm(before[:, None] - before[None], axis=-1) < radius  # [n, n]
    count = near.sum(axis=1)
    w = near.astype(np.float64)
    mb = (w @ before) / count[:, None]
    ma = (w @ after) / count[:, None]
    # Centred coordinates of every neighbour j for every point i: [n, n, 2].
    pb = before[None] - mb[:, None]
    pa = after[None] - ma[:, None]
    norm = np.sum(w * np.sum(pb * pb, axis=-1), axis=1)
    a = np.sum(w * (pb[..., 0] * pa[..., 0] + pb[..., 1] * pa[..., 1]), axis=1) / np.maximum(norm, 1e-9)
    b = np.sum(w * (pb[..., 0] * pa[..., 1] - pb[..., 1] * pa[..., 0]), axis=1) / np.maximum(norm, 1e-9)
    scale = np.hypot(a, b)
    good = (count >= 4) & (norm > 4 * 100.0) & (scale > 0.8) & (scale < 1.25)
    out = np.stack([np.stack([a, -b], -1), np.stack([b, a], -1)], -2).astype(np.float32)
    out[~good] = np.eye(2, dtype=np.float32)
    return out


def _normalised_tiles(tiles: np.ndarray) -> np.ndarray:
    """[n, B, B] float -> uint8 tiles with mean 128 and standard deviation 40 each."""
    mean = tiles.mean(axis=(1, 2), keepdims=True)
    std = tiles.std(axis=(1, 2), keepdims=True)
    out = (tiles - mean) * (40.0 / np.maximum(std, 1.0)) + 128.0
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def _no_keypoints() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return (np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros(0, np.float32),
            np.zeros((0, 128), np.float32))


def _keypoints_in(keypoints: tuple[np.ndarray, ...], roi: tuple[int, int, int, int] | None):
    """The keypoints (xy, size, angle, desc) whose xy lies in roi (x0, y0, x1, y1); all if None."""
    if roi is None:
        return keypoints
    xy = keypoints[0]
    x0, y0, x1, y1 = roi
    inside = (xy[:, 0] >= x0) & (xy[:, 0] < x1) & (xy[:, 1] >= y0) & (xy[:, 1] < y1)
    return tuple(a[inside] for a in keypoints)


def _gray(frame: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY)


def _patch(gray: np.ndarray, xy: np.ndarray, radius: int) -> np.ndarray:
    size = 2 * radius + 1
    return cv2.getRectSubPix(gray, (size, size), (float(xy[0]), float(xy[1])),
                             patchType=cv2.CV_32F)


def _patches(gray: np.ndarray, xy: np.ndarray, radius: int) -> np.ndarray:
    return np.stack([_patch(gray, p, radius) for p in xy])


def _patch_stack(big: np.ndarray, radius: int) -> np.ndarray:
    """Centre crops of radius `radius` from patches of radius 2 * radius."""
    return big[:, radius:3 * radius + 1, radius:3 * radius + 1].copy()


def _ncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Zero-mean normalised cross-correlation of patch stacks [N, P, P] -> [N]."""
    a = a.reshape(a.shape[0], -1) - a.reshape(a.shape[0], -1).mean(axis=1, keepdims=True)
    b = b.reshape(b.shape[0], -1) - b.reshape(b.shape[0], -1).mean(axis=1, keepdims=True)
    den = np.sqrt((a * a).sum(axis=1) * (b * b).sum(axis=1))
    return np.where(den > 1e-6, (a * b).sum(axis=1) / np.maximum(den, 1e-6), 0.0).astype(np.float32)


def _warp_patch(big: np.ndarray, scale: float, angle: float, radius: int, big_radius: int,
                linear: np.ndarray | None = None) -> np.ndarray:
    """The patch as it should look in a frame related by (scale, angle rad), or by the 2x2
    `linear` map if given -> [2r+1]^2."""
    if linear is None:
        m = cv2.getRotationMatrix2D((float(big_radius), float(big_radius)), -np.rad2deg(angle), scale)
    else:
        m = np.zeros((2, 3))
        m[:, :2] = linear
        m[:, 2] = big_radius - linear @ np.array([big_radius, big_radius], np.float64)
    m[:, 2] += radius - big_radius
    size = 2 * radius + 1
    return cv2.warpAffine(big, m, (size, size), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)


def _match_template(gray: np.ndarray, template: np.ndarray, centre: np.ndarray,
                    search_radius: int, margin: float = 0.1,
                    exclusion: int = 3) -> tuple[np.ndarray, float] | None:
    """Best normalised-correlation position of `template` within `search_radius` of `centre`.

    Returns (xy sub-pixel, score), or None if the window leaves no room inside the image or
    the best correlation lies on the window's border.
    The score is lowered to the best correlation farther than `exclusion` px from the peak
    when that one is within `margin` of the peak (an ambiguous match scores as ambiguous).
    """
    h, w = gray.shape
    r = template.shape[0] // 2
    cx, cy = int(round(float(centre[0]))), int(round(float(centre[1])))
    x0, x1 = max(cx - search_radius - r, 0), min(cx + search_radius + r + 1, w)
    y0, y1 = max(cy - search_radius - r, 0), min(cy + search_radius + r + 1, h)
    if x1 - x0 < 2 * r + 1 or y1 - y0 < 2 * r + 1:
        return None
    window = gray[y0:y1, x0:x1].astype(np.float32)
    score = cv2.matchTemplate(window, template.astype(np.float32), cv2.TM_CCOEFF_NORMED)
    iy, ix = np.unravel_index(int(np.argmax(score)), score.shape)
    best = float(score[iy, ix])
    # A smooth patch correlates almost as well a few pixels off as on target: such a peak is
    # no evidence of where the point is. Ask for a margin over everything outside the peak.
    if not (0 < iy < score.shape[0] - 1 and 0 < ix < score.shape[1] - 1):
        # The best value on the window's border is the slope of a peak outside the window
        # (or of the image's border), not a location.
        return None
    rest = score.copy()
    rest[max(iy - exclusion, 0):iy + exclusion + 1, max(ix - exclusion, 0):ix + exclusion + 1] = -1.0
    if rest.size and best - float(rest.max()) < margin:
        best = min(best, float(rest.max()))
    peak = float(score[iy, ix])
    dx = _parabola_peak(score[iy, ix - 1], peak, score[iy, ix + 1])
    dy = _parabola_peak(score[iy - 1, ix], peak, score[iy + 1, ix])
    return np.array([x0 + ix + r + dx, y0 + iy + r + dy], np.float32), best


def _parabola_peak(left: float, centre: float, right: float) -> float:
    den = left - 2 * centre + right
    return float(np.clip(0.5 * (left - right) / den, -0.5, 0.5)) if den < 0 else 0.0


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
