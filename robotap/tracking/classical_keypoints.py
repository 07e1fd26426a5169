"""A recorded video's SIFT keypoints kept on disk between dense trackings of it.

The plan builder tracks every demo twice with the classical tracker: its dense points, then
the extra points near the selected ones. Both passes search the same frames with the same
detector, and SIFT is about half of the second pass's cost, so the first pass's keypoints
are stored and the second reads them instead of detecting again. Stored exactly (float32
positions, sizes and angles; OpenCV's SIFT descriptors are whole numbers in 0..255, kept as
uint8), so tracks made from a stored file are the tracks made without one.

File: one .npz per video, `frames` [F] int (the frames detected), `counts` [F] int
(keypoints per frame), and the keypoints of all those frames one after another: `xy`
[M, 2] float32, `size` [M] float32, `angle` [M] float32, `desc` [M, 128] uint8.
"""

from __future__ import annotations

import logging
import zipfile
from pathlib import Path

import numpy as np

from robotap.atomic import atomic_path

log = logging.getLogger(__name__)

Keypoints = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # xy, size, angle, desc


def save_keypoints(path: Path, detections: dict[int, Keypoints]) -> None:
    """Write `detections` (frame -> (xy [M, 2], size [M], angle [M], desc [M, 128] float32
    whole numbers in 0..255)) to `path`, atomically."""
    frames = np.array(sorted(detections), np.int64)
    parts = [detections[int(t)] for t in frames]

    def joined(i: int, shape: tuple[int, ...]) -> np.ndarray:
        # A leading empty block keeps the shape and dtype when there are no frames.
        return np.concatenate([np.zeros(shape, np.float32), *(p[i] for p in parts)])

    desc = joined(3, (0, 128))
    as_bytes = desc.astype(np.uint8)
    if not np.array_equal(as_bytes, desc):
        raise ValueError("SIFT descriptors are not whole numbers in 0..255: they cannot be "
                         "stored exactly as uint8")
    arrays = {
        "frames": frames,
        "counts": np.array([len(p[0]) for p in parts], np.int64),
        "xy": joined(0, (0, 2)), "size": joined(1, (0,)), "angle": joined(2, (0,)),
        "desc": as_bytes,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)


def load_keypoints(path: Path, num_frames: int) -> dict[int, Keypoints]:
    """The detections stored at `path` for a video of `num_frames` frames; {} when there is
    no file, or (logged, and then detected again) when it cannot be read or does not fit."""
    if not path.exists():
        return {}
    try:
        with np.load(path) as z:
            frames, counts = z["frames"], z["counts"]
            xy, size, angle = z["xy"], z["size"], z["angle"]
            desc = z["desc"].astype(np.float32)
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
        log.warning("stored keypoints %s unreadable (%s): detecting again", path, exc)
        return {}
    m = int(counts.sum()) if counts.size else 0
    fits = (frames.ndim == 1 and counts.shape == frames.shape and (counts >= 0).all()
            and xy.shape == (m, 2) and size.shape == (m,) and angle.shape == (m,)
            and desc.shape == (m, 128)
            and ((frames >= 0) & (frames < num_frames)).all())
    if not fits:
        log.warning("stored keypoints %s do not fit a video of %d frames: detecting again",
                    path, num_frames)
        return {}
    ends = np.cumsum(counts)
    out: dict[int, Keypoints] = {}
    for t, lo, hi in zip(frames, ends - counts, ends, strict=True):
        out[int(t)] = (xy[lo:hi].astype(np.float32), size[lo:hi].astype(np.float32),
                       angle[lo:hi].astype(np.float32), desc[lo:hi])
    return out
