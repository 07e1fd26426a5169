"""Reading videos and TAP-Vid datasets from disk, and generated videos with known tracks.

- `read_video(path)`: an .mp4 (or anything OpenCV decodes) or a .npy/.npz holding uint8
  [T, H, W, 3] RGB -> that array.
- `load_tapvid_dataset(path)`: the TAP-Vid pickle format (TAP-Vid-DAVIS, RGB-Stacking, the
  RoboTAP dataset) -> list of `TapVidVideo`.
- `synthetic_plane_video(...)`: a textured plane moved by known homographies, with an
  occluder, and its exact ground-truth tracks; what the classical tracker's figures and the
  CLI tests are measured on.

Conventions (SPEC §3): tracks are (x, y) raster pixels (pixel (i, j) covers [j, j+1) x
[i, i+1), centre at +0.5); TAP-Vid stores points normalised to [0, 1] in the same frame.
"""

from __future__ import annotations

import os
import pickle
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from robotap.atomic import atomic_path


class VideoReadError(ValueError):
    """A video or dataset file that cannot be used; the message names the file and the problem."""


def read_video(path: str | os.PathLike[str]) -> np.ndarray:
    """The frames of `path` as uint8 [T, H, W, 3] RGB.

    .npy: the array itself. .npz: the only array, or the one named `video` or `frames`.
    Anything else is decoded with OpenCV (mp4, avi, ...), BGR converted to RGB.
    """
    path = Path(path)
    if not path.is_file():
        raise VideoReadError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            frames = np.load(path, allow_pickle=False)
        except ValueError as e:
            raise VideoReadError(f"{path}: not a plain .npy array ({e})") from e
    elif suffix == ".npz":
        with np.load(path, allow_pickle=False) as archive:
            names = archive.files
            key = next((k for k in ("video", "frames") if k in names), None)
            if key is None and len(names) == 1:
                key = names[0]
            if key is None:
                raise VideoReadError(
                    f"{path}: .npz holds {names}; expected one array or one named 'video'/'frames'"
                )
            frames = archive[key]
    else:
        frames = _decode_with_opencv(path)
    return check_video(frames, what=str(path))


def check_video(frames: np.ndarray, what: str = "video") -> np.ndarray:
    """`frames` if it is uint8 [T, H, W, 3] with T >= 1; else VideoReadError naming `what`."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] < 1:
        raise VideoReadError(f"{what}: expected uint8 [T, H, W, 3] frames, got shape {frames.shape}")
    if frames.dtype != np.uint8:
        raise VideoReadError(f"{what}: expected dtype uint8, got {frames.dtype}")
    return frames


def _decode_with_opencv(path: Path) -> np.ndarray:
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise VideoReadError(f"{path}: OpenCV cannot open it as a video")
    frames = []
    try:
        while True:
            ok, bgr = capture.read()
            if not ok:
                break
            frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    finally:
        capture.release()
    if not frames:
        raise VideoReadError(f"{path}: no frames could be decoded")
    return np.stack(frames)


def write_video_mp4(path: str | os.PathLike[str], frames: np.ndarray, fps: float = 10.0,
                    codec: str = "h264") -> None:
    """Write uint8 [T, H, W, 3] RGB as an .mp4 at `fps`, atomically: H.264 that browsers play
    (OpenCV's own writer only has mp4v, which they do not), or any of
    `video_codec.CODECS`."""
    from robotap.tracking.video_codec import encode_video

    frames = check_video(frames)
    encode_video(path, frames, np.arange(len(frames)) / float(fps), codec)


@dataclass(frozen=True)
class TapVidVideo:
    """One annotated video.

    frames: [T, H, W, 3] uint8 RGB.
    points: [N, T, 2] float, (x, y) normalised to [0, 1] of the frame.
    occluded: [N, T] bool, True = occluded.
    """

    name: str
    frames: np.ndarray
    points: np.ndarray
    occluded: np.ndarray


def load_tapvid_dataset(path: str | os.PathLike[str]) -> list[TapVidVideo]:
    """Read a TAP-Vid pickle: a dict {name: video} or a list of videos, where each video is a
    dict with `video` ([T, H, W, 3] uint8, or a list of JPEG/PNG bytes), `points` [N, T, 2] in
    [0, 1] (x, y) and `occluded` [N, T] bool.

    Pickles can run code when loaded: only open dataset files you trust.
    """
    path = Path(path)
    if not path.is_file():
        raise VideoReadError(f"{path}: no such file")
    try:
        with open(path, "rb") as f:
            data = pickle.load(f)
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError) as e:
        raise VideoReadError(f"{path}: not a readable pickle ({e})") from e
    if isinstance(data, dict):
        items = [(str(k), v) for k, v in data.items()]
    elif isinstance(data, list | tuple):
        items = [(str(i), v) for i, v in enumerate(data)]
    else:
        raise VideoReadError(f"{path}: expected a dict or list of videos, got {type(data).__name__}")
    if not items:
        raise VideoReadError(f"{path}: holds no videos")
    return [_tapvid_video(name, entry, f"{path}[{name!r}]") for name, entry in items]


def _tapvid_video(name: str, entry: object, where: str) -> TapVidVideo:
    if not isinstance(entry, dict):
        raise VideoReadError(f"{where}: expected a dict with video/points/occluded, got {type(entry).__name__}")
    for key in ("video", "points", "occluded"):
        if key not in entry:
            raise VideoReadError(f"{where}: missing key {key!r} (has {sorted(entry)})")
    video = entry["video"]
    if isinstance(video, list | tuple) and video and isinstance(video[0], bytes | bytearray | np.bytes_):
        decoded = []
        for i, blob in enumerate(video):
            bgr = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise VideoReadError(f"{where}.video[{i}]: cannot decode image bytes")
            decoded.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        video = np.stack(decoded)
    frames = check_video(np.asarray(video), what=f"{where}.video")
    points = np.asarray(entry["points"], dtype=np.float64)
    occluded = np.asarray(entry["occluded"]).astype(bool)
    t = frames.shape[0]
    if points.ndim != 3 or points.shape[1:] != (t, 2):
        raise VideoReadError(f"{where}.points: expected [N, {t}, 2], got {points.shape}")
    if occluded.shape != points.shape[:2]:
        raise VideoReadError(f"{where}.occluded: expected {points.shape[:2]}, got {occluded.shape}")
    return TapVidVideo(name=name, frames=frames, points=points, occluded=occluded)


# ---------------------------------------------------------------------------------------------
# Generated videos with exact tracks.


@dataclass(frozen=True)
class SyntheticVideo:
    """frames [T, H, W, 3] uint8; tracks [N, T, 2] (x, y) raster px; occluded [N, T] bool;
    plane_points [N, 2] (x, y) raster px of the texture (pass them to another video of the same
    texture to get the same physical points there)."""

    frames: np.ndarray
    tracks: np.ndarray
    occluded: np.ndarray
    plane_points: np.ndarray


def plane_texture(size: int, rng: np.random.Generator) -> np.ndarray:
    """A [size, size, 3] uint8 texture with structure at several scales (blobs, edges, corners)."""
    coarse = rng.uniform(0, 255, (size // 16, size // 16, 3)).astype(np.float32)
    fine = rng.uniform(-60, 60, (size // 4, size // 4, 3)).astype(np.float32)
    tex = cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC)
    tex += cv2.resize(fine, (size, size), interpolation=cv2.INTER_LINEAR)
    for _ in range(size // 4):
        h, w = rng.integers(4, size // 24, 2)
        y0, x0 = rng.integers(0, size - h), rng.integers(0, size - w)
        tex[y0:y0 + h, x0:x0 + w] = rng.uniform(0, 255, 3)
    return np.clip(tex, 0, 255).astype(np.uint8)


def synthetic_plane_video(
    num_frames: int = 24,
    height: int = 256,
    width: int = 256,
    num_points: int = 32,
    seed: int = 0,
    motion: float = 1.0,
    occluder: bool = True,
    gain: float = 1.0,
    noise_std: float = 0.0,
    texture: np.ndarray | None = None,
    plane_points: np.ndarray | None = None,
) -> SyntheticVideo:
    """A textured plane seen through a smooth sequence of homographies, with an optional solid
    occluder bar sweeping across, and the exact tracks of `num_points` plane points.

    motion: scales the per-frame motion (1.0: up to about 3 px/frame translation, 0.5 deg/frame
        rotation, 0.5 %/frame zoom, mild perspective).
    gain, noise_std: photometric change (the same plane under other lighting), for
        cross-video queries.
    texture: the plane's [S, S, 3] uint8 image (share it between videos of the same scene).
    plane_points: [N, 2] texture raster (x, y) of the points to track; by default N =
        `num_points` points drawn where the plane is visible in frame 0, away from its borders.
    """
    rng = np.random.default_rng(seed)
    if texture is None:
        texture = plane_texture(2 * max(height, width), np.random.default_rng(seed + 10_000))
    size = texture.shape[0]
    # Plane coordinates -> image: start centred, then drift.
    phase = rng.uniform(0, 2 * np.pi, 6)
    frames = np.empty((num_frames, height, width, 3), np.uint8)
    homographies = []
    for t in range(num_frames):
        s = t * motion
        angle = np.deg2rad(0.5 * s * np.sin(phase[0]))
        zoom = 1.0 + 0.005 * s * np.sin(phase[1])
        tx = 3.0 * s * np.cos(phase[2]) + 4.0 * np.sin(0.2 * s + phase[3])
        ty = 3.0 * s * np.sin(phase[2]) + 4.0 * np.cos(0.2 * s + phase[4])
        persp = 2e-5 * np.sin(0.1 * s + phase[5]) * min(1.0, s / 5 + 0.2)
        c, sn = np.cos(angle) * zoom, np.sin(angle) * zoom
        centre = np.array([[1, 0, -size / 2], [0, 1, -size / 2], [0, 0, 1]])
        rot = np.array([[c, -sn, 0], [sn, c, 0], [persp, -persp, 1]])
        shift = np.array([[1, 0, width / 2 + tx], [0, 1, height / 2 + ty], [0, 0, 1]])
        h = shift @ rot @ centre
        homographies.append(h)
        # warpPerspective works in pixel-centre coordinates; raster = centre + 0.5 on both
        # sides, so the same matrix conjugated by the half-pixel shift maps raster to raster.
        half = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
        h_pix = np.linalg.inv(half) @ h @ half
        img = cv2.warpPerspective(texture, h_pix, (width, height), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=(40, 40, 40))
        frames[t] = img
    frames_f = frames.astype(np.float32) * gain
    if noise_std > 0:
        frames_f += rng.normal(0, noise_std, frames_f.shape).astype(np.float32)

    if plane_points is None:
        # Plane points visible in frame 0, at least 16 px inside the image.
        img_pts = np.stack([rng.uniform(16, width - 16, num_points),
                            rng.uniform(16, height - 16, num_points)], axis=-1)
        plane_pts = _apply_homography(np.linalg.inv(homographies[0]), img_pts)
    else:
        plane_pts = np.asarray(plane_points, dtype=np.float64).reshape(-1, 2)
    tracks = np.stack([_apply_homography(h, plane_pts) for h in homographies], axis=1)
    occluded = ((tracks[..., 0] < 0) | (tracks[..., 0] >= width)
                | (tracks[..., 1] < 0) | (tracks[..., 1] >= height))
    if occluder:
        bar_w = max(12, width // 8)
        bar_colour = np.array([200.0, 30.0, 160.0]) * gain
        for t in range(num_frames):
            # Sweeps left to right through the middle third of the video.
            x0 = (t - num_frames / 3) / (num_frames / 3) * width
            lo, hi = int(round(x0)), int(round(x0)) + bar_w
            if hi <= 0 or lo >= width:
                continue
            frames_f[t, :, max(lo, 0):min(hi, width)] = bar_colour
            occluded[:, t] |= (tracks[:, t, 0] >= lo) & (tracks[:, t, 0] < hi)
    frames = np.clip(np.round(frames_f), 0, 255).astype(np.uint8)
    return SyntheticVideo(frames=frames, tracks=tracks.astype(np.float32), occluded=occluded,
                          plane_points=plane_pts.astype(np.float32))


def _apply_homography(h: np.ndarray, xy: np.ndarray) -> np.ndarray:
    p = np.concatenate([xy, np.ones_like(xy[..., :1])], axis=-1) @ h.T
    return p[..., :2] / p[..., 2:]


def write_tapvid_pickle(path: str | os.PathLike[str], videos: dict[str, SyntheticVideo]) -> None:
    """Write `videos` in the TAP-Vid pickle format (points normalised to [0, 1]), atomically."""
    path = Path(path)
    data = {}
    for name, v in videos.items():
        h, w = v.frames.shape[1:3]
        data[name] = {
            "video": v.frames,
            "points": (v.tracks / np.array([w, h], np.float32)).astype(np.float32),
            "occluded": v.occluded,
        }
    with atomic_path(path, ".pkl") as tmp, open(tmp, "wb") as f:
        pickle.dump(data, f)
