"""Image primitives of the classical tracker (tracking/classical.py), in OpenCV pixel-centre
coordinates (raster - 0.5): patches, normalised correlation, template search, LK alignment of
reference patches. Pure functions of arrays."""

from __future__ import annotations

import cv2
import numpy as np


def lk_align(gray: np.ndarray, references: np.ndarray, xy: np.ndarray, radius: int,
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
    ref = normalised_tiles(np.asarray(references, np.float32)).reshape(-1, big)
    if warps is None:
        tiles = np.stack([cv2.getRectSubPix(gray, (big, big), (float(x), float(y)),
                                            patchType=cv2.CV_32F) for x, y in xy])
    else:
        tiles = warped_patches(gray, xy, warps, centre)
    cur = normalised_tiles(tiles).reshape(-1, big)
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


def warped_patches(gray: np.ndarray, xy: np.ndarray, warps: np.ndarray, radius: int) -> np.ndarray:
    """Patches [n, 2r+1, 2r+1] float32 of `gray` around `xy` [n, 2], sampled through `warps`
    [n, 2, 2] (patch offset -> image offset), so they line up with the reference patches."""
    size = 2 * radius + 1
    out = np.empty((len(xy), size, size), np.float32)
    # Every point's affine map at once ([n, 2, 3] float64: the warp, and the offset that puts
    # the patch centre on the point); only the warps themselves are one OpenCV call each.
    warps = np.asarray(warps)
    m = np.empty((len(xy), 2, 3))
    m[:, :, :2] = warps
    m[:, :, 2] = np.asarray(xy) - (warps[:, :, 0] * np.float64(radius) + warps[:, :, 1] * np.float64(radius))
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    for k in range(len(xy)):
        out[k] = cv2.warpAffine(gray, m[k], (size, size), flags=flags,
                                borderMode=cv2.BORDER_REPLICATE)
    return out


def pairwise_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distances [n, m] between points a [n, 2] and b [m, 2], in their dtype.

    The same values as `np.linalg.norm(a[:, None] - b[None], axis=-1)` (which sums the two
    squares and takes the root), without building and reducing the [n, m, 2] array: the
    planner's tracking calls this for hundreds of points against hundreds every frame."""
    dx = a[:, None, 0] - b[None, :, 0]
    dy = a[:, None, 1] - b[None, :, 1]
    return np.sqrt(dx * dx + dy * dy)


def similarity_steps(before: np.ndarray, after: np.ndarray, radius: float) -> np.ndarray:
    """Per point, the 2x2 similarity (zoom, rotation) that best maps the positions of its
    neighbours within `radius` from `before` [n, 2] to `after` [n, 2] (least squares about
    their centroid). Identity where fewer than 4 neighbours, too little spread, or an
    implausible step (scale outside 0.8..1.25)."""
    n = before.shape[0]
    eye = np.tile(np.eye(2, dtype=np.float32), (n, 1, 1))
    if n < 4:
        return eye
    near = pairwise_distances(before, before) < radius  # [n, n]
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


def normalised_tiles(tiles: np.ndarray) -> np.ndarray:
    """[n, B, B] float -> uint8 tiles with mean 128 and standard deviation 40 each."""
    # `tiles.mean` and `tiles.std` over axes (1, 2), spelt as the ufunc reductions they
    # make (the same sums in the same order, so the same bits) without their Python layers:
    # this runs once per LK alignment, mostly of a single tile.
    n, count = tiles.shape[0], tiles.shape[1] * tiles.shape[2]
    flat = tiles.reshape(n, count)
    mean = np.add.reduce(flat, axis=1, keepdims=True) / count
    centred = flat - mean
    std = np.sqrt(np.add.reduce(centred * centred, axis=1, keepdims=True) / count)
    out = (centred * (40.0 / np.maximum(std, 1.0)) + 128.0).reshape(tiles.shape)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def no_keypoints() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return (np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros(0, np.float32),
            np.zeros((0, 128), np.float32))


def keypoints_in(keypoints: tuple[np.ndarray, ...], roi: tuple[int, int, int, int] | None):
    """The keypoints (xy, size, angle, desc) whose xy lies in roi (x0, y0, x1, y1); all if None."""
    if roi is None:
        return keypoints
    xy = keypoints[0]
    x0, y0, x1, y1 = roi
    inside = (xy[:, 0] >= x0) & (xy[:, 0] < x1) & (xy[:, 1] >= y0) & (xy[:, 1] < y1)
    return tuple(a[inside] for a in keypoints)


def gray(frame: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY)


def patch(gray: np.ndarray, xy: np.ndarray, radius: int) -> np.ndarray:
    size = 2 * radius + 1
    return cv2.getRectSubPix(gray, (size, size), (float(xy[0]), float(xy[1])),
                             patchType=cv2.CV_32F)


def patches(gray: np.ndarray, xy: np.ndarray, radius: int) -> np.ndarray:
    return np.stack([patch(gray, p, radius) for p in xy])


def patch_stack(big: np.ndarray, radius: int) -> np.ndarray:
    """Centre crops of radius `radius` from patches of radius 2 * radius."""
    return big[:, radius:3 * radius + 1, radius:3 * radius + 1].copy()


def ncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Zero-mean normalised cross-correlation of patch stacks [N, P, P] -> [N]."""
    a = a.reshape(a.shape[0], -1) - a.reshape(a.shape[0], -1).mean(axis=1, keepdims=True)
    b = b.reshape(b.shape[0], -1) - b.reshape(b.shape[0], -1).mean(axis=1, keepdims=True)
    den = np.sqrt((a * a).sum(axis=1) * (b * b).sum(axis=1))
    return np.where(den > 1e-6, (a * b).sum(axis=1) / np.maximum(den, 1e-6), 0.0).astype(np.float32)


def warp_patch(big: np.ndarray, scale: float, angle: float, radius: int, big_radius: int,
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


def match_template(gray: np.ndarray, template: np.ndarray, centre: np.ndarray,
                    search_radius: int, margin: float = 0.1, exclusion: int = 3,
                    accept: float = -np.inf, score_if_rejected: bool = True
                    ) -> tuple[np.ndarray | None, float] | None:
    """Best normalised-correlation position of `template` within `search_radius` of `centre`.

    gray: the frame, uint8 or (cheaper when one frame is searched many times) float32.
    Returns (xy sub-pixel, score), or None if the window leaves no room inside the image or
    the best correlation lies on the window's border; xy is None when the score is below
    `accept` (the caller would reject it: the sub-pixel fit is skipped).
    The score is lowered to the best correlation farther than `exclusion` px from the peak
    when that one is within `margin` of the peak (an ambiguous match scores as ambiguous).
    score_if_rejected False: a caller that ignores the score of a rejected match gets
    (None, the peak's raw score) as soon as the peak is below `accept`, without the ambiguity
    check (the position and the score of an accepted match are the same either way).
    """
    # This runs ~10^5 times per demo tracked (every lost or not yet found point, every
    # frame): scalar Python arithmetic on purpose, numpy only for the window.
    h, w = gray.shape
    r = template.shape[0] // 2
    cx, cy = int(round(float(centre[0]))), int(round(float(centre[1])))
    x0, x1 = max(cx - search_radius - r, 0), min(cx + search_radius + r + 1, w)
    y0, y1 = max(cy - search_radius - r, 0), min(cy + search_radius + r + 1, h)
    if x1 - x0 < 2 * r + 1 or y1 - y0 < 2 * r + 1:
        return None
    window = gray[y0:y1, x0:x1]
    if window.dtype != np.float32:
        window = window.astype(np.float32)
    if template.dtype != np.float32:
        template = template.astype(np.float32)
    score = cv2.matchTemplate(window, template, cv2.TM_CCOEFF_NORMED)
    rows, cols = score.shape
    iy, ix = divmod(int(score.argmax()), cols)
    best_raw = best = float(score[iy, ix])
    # A smooth patch correlates almost as well a few pixels off as on target: such a peak is
    # no evidence of where the point is. Ask for a margin over everything outside the peak.
    if not (0 < iy < rows - 1 and 0 < ix < cols - 1):
        # The best value on the window's border is the slope of a peak outside the window
        # (or of the image's border), not a location.
        return None
    if not score_if_rejected and best < accept:
        return None, best
    left, right, up, down = score[iy, ix - 1], score[iy, ix + 1], score[iy - 1, ix], score[iy + 1, ix]
    score[max(iy - exclusion, 0):iy + exclusion + 1, max(ix - exclusion, 0):ix + exclusion + 1] = -1.0
    rest = float(score.max())
    if best - rest < margin:
        best = min(best, rest)
    if best < accept:
        return None, best
    dx = parabola_peak(left, best_raw, right)
    dy = parabola_peak(up, best_raw, down)
    return np.array([x0 + ix + r + dx, y0 + iy + r + dy], np.float32), best


def parabola_peak(left: float, centre: float, right: float) -> float:
    """Sub-pixel offset in [-0.5, 0.5] of a parabola's vertex through three samples (0 where
    they do not make a peak); in the samples' own precision (float32 scores stay float32)."""
    den = left - 2 * centre + right
    return float(min(max(0.5 * (left - right) / den, -0.5), 0.5)) if den < 0 else 0.0
