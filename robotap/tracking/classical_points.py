"""The classical tracker's per-point state machine (tracking/classical.py): tracking, drift
correction, reference renewal, and the searches for lost points (near a neighbours' guess,
where the query frame saw it, in a window, on the whole frame)."""

from __future__ import annotations

import cv2
import numpy as np

from robotap.arrays import unpack
from robotap.tracking import classical_image as im
from robotap.tracking.config_classical import ClassicalTrackerConfig
from robotap.tracking.protocol import QueryFeatures


class PointSet:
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
        self.reference = im.patch_stack(self.reference_big, r)  # [N, 2r+1, 2r+1], for NCC
        # [N, 2, 2]: how the reference patch maps into the current frame (the similarity the
        # neighbours' motion accumulates since the reference was taken: zoom, rotation).
        self.warp = np.tile(np.eye(2, dtype=np.float32), (n, 1, 1))
        # The local search's template of a lost point (its reference seen through its warp),
        # kept while neither changes: a lost point's warp and reference stay as they were.
        self.template = np.zeros_like(self.reference)
        self.template_warp = np.full_like(self.warp, np.nan)  # the warp it was made for
        self.gray32: np.ndarray | None = None  # the frame being searched, as float32
        self._gray32_of: np.ndarray | None = None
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
                      frame_hw: tuple[int, int], detect) -> PointSet:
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
                self.warp[good] = im.similarity_steps(p0.reshape(-1, 2)[ok], p1[ok],
                                                    cfg.neighbour_radius_px) @ self.warp[good]
            if good.size and cfg.drift_correction:
                self._correct_drift(gray, good)
            if good.size:
                self.ncc[good] = im.ncc(im.warped_patches(gray, self.xy[good], self.warp[good], r),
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
            self.reference[idx] = im.patch_stack(self.f["patches"][idx], cfg.patch_radius_px)
            self.warp[idx] = np.eye(2, dtype=np.float32)
            self.template_warp[idx] = np.nan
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

    def _frame32(self, gray: np.ndarray) -> np.ndarray:
        """`gray` as float32, converted once per frame (every template search reads it)."""
        if self._gray32_of is not gray:
            self.gray32, self._gray32_of = gray.astype(np.float32), gray
        return self.gray32  # type: ignore[return-value]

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
        shift, ok = im.lk_align(gray, self.reference_big[idx], self.xy[idx],
                              self.cfg.patch_radius_px, self.cfg.drift_correction_max_px,
                              self.warp[idx])
        self.xy[idx[ok]] += shift[ok]

    def _renew_reference(self, gray: np.ndarray, idx: np.ndarray) -> None:
        """The current look of points `idx` becomes their reference (warp back to identity)."""
        if idx.size == 0:
            return
        r = self.cfg.patch_radius_px
        self.reference_big[idx] = im.patches(gray, self.xy[idx], 2 * r)
        self.reference[idx] = im.patch_stack(self.reference_big[idx], r)
        self.warp[idx] = np.eye(2, dtype=np.float32)
        self.template_warp[idx] = np.nan

    def _carry_with_neighbours(self, lost: np.ndarray, motion: np.ndarray, moved: np.ndarray) -> None:
        """Lost points follow the median motion of moving points within `neighbour_radius_px`."""
        src = np.flatnonzero(moved & self.visible)
        if src.size == 0:
            return
        d = im.pairwise_distances(self.xy[lost], self.xy[src])
        near = d < self.cfg.neighbour_radius_px  # [L, S]
        has = near.any(axis=1)
        if not has.any():
            return
        self.xy[lost[has]] += masked_median(motion[src], near[has])

    def _local_search(self, gray: np.ndarray, lost: np.ndarray) -> None:
        """Find each lost point's acquisition patch near its current guess."""
        cfg = self.cfg
        # np.allclose(warp, I, atol=1e-3) for every lost point at once (one call per point
        # was a quarter of a dense tracking's time).
        eye = np.eye(2)
        warped = ~np.all(np.abs(self.warp[lost] - eye) <= 1e-3 + 1e-5 * eye, axis=(1, 2))
        stale = lost[warped & ~np.all(self.template_warp[lost] == self.warp[lost], axis=(1, 2))]
        for i in stale:
            self.template[i] = im.warp_patch(self.reference_big[i], 1.0, 0.0,
                                             cfg.patch_radius_px, 2 * cfg.patch_radius_px,
                                             self.warp[i])
        self.template_warp[stale] = self.warp[stale]
        gray32 = self._frame32(gray)
        for i, is_warped in zip(lost, warped, strict=True):
            template = self.template[i] if is_warped else self.reference[i]
            found = im.match_template(gray32, template, self.xy[i], cfg.local_search_radius_px,
                                      accept=cfg.reacquire_min_ncc)
            if found is None:
                continue
            xy, self.ncc[i] = found
            if xy is not None:
                # One point per LK call: a stack of them gives other shifts (OpenCV's LK is
                # not separable over the stacked tiles), and the tracks would change.
                shift, ok = im.lk_align(gray, self.reference_big[i][None], xy[None],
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
        gray32 = self._frame32(gray)
        for i in idx:
            found = im.match_template(gray32, self.reference[i], self.xy[i],
                                      cfg.local_search_radius_px, accept=cfg.prior_min_ncc,
                                      score_if_rejected=False)
            if found is None or found[0] is None:
                continue
            xy = found[0]
            shift, ok = im.lk_align(gray, self.reference_big[i][None], xy[None],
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
            close = im.pairwise_distances(v, v) < cfg.vote_tolerance_px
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
            template = im.warp_patch(self.f["patches"][i], sim_scale, sim_angle, cfg.patch_radius_px, r2)
            found = im.match_template(self._frame32(gray), template, guess,
                                      cfg.acquire_search_radius_px, accept=cfg.acquire_min_ncc)
            if found is None:
                continue
            xy, score = found
            if xy is not None:
                # Correlation peaks of smooth patches are broad; LK against the warped query
                # patch puts the point to a fraction of a pixel.
                big = im.warp_patch(self.f["patches"][i], sim_scale, sim_angle, r2, r2)
                shift, ok = im.lk_align(gray, big[None], xy[None], cfg.patch_radius_px, 2.0)
                if ok[0]:
                    xy = xy + shift[0]
                self.xy[i] = xy
                self.visible[i] = True
                self.acquired[i] = True
                # From now on the point must look like it looks in *this* video.
                self._renew_reference(gray, np.array([i]))
                self.ncc[i] = 1.0


def masked_median(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per row of `mask` [L, S] bool (each row with at least one True), the median of the rows
    of `values` [S, C] it selects, per column -> [L, C] in values' dtype. The middle one of an
    odd count, the mean of the two middle ones of an even count: what `np.nanmedian` gives
    for the same selection, without building the [L, S, C] masked array it sorts."""
    count = mask.sum(axis=1)
    lo_rank, hi_rank = (count - 1) // 2, count // 2  # 0-based ranks of the middle ones
    out = np.empty((mask.shape[0], values.shape[1]), values.dtype)
    for c in range(values.shape[1]):
        order = np.argsort(values[:, c], kind="stable")
        # Rank of each selected value among its row's selection, in sorted order.
        rank = np.cumsum(mask[:, order], axis=1) - 1
        sorted_vals = values[order, c]
        pick = mask[:, order]
        lo = sorted_vals[np.argmax(pick & (rank == lo_rank[:, None]), axis=1)]
        hi = sorted_vals[np.argmax(pick & (rank == hi_rank[:, None]), axis=1)]
        out[:, c] = np.where(count % 2 == 1, lo, (lo + hi) / values.dtype.type(2))
    return out
