"""Video files with PyAV (FFmpeg): H.264 that browsers play, AV1 as LeRobot writes it, and a
lossless H.264 whose frames decode to the very pixels that went in.

A point tracker's query features depend on exact pixels, so anything robotap reads back to
plan from is either lossless or measured: `CODECS` says which.

- `encode_video(path, frames, times_s, codec)`: uint8 [T, H, W, 3] RGB -> an .mp4, frame k
  shown at `times_s[k]` (variable frame rate kept to 1/90000 s, MPEG's clock).
- `decode_video(path)`: -> (uint8 [T, H, W, 3] RGB, float [T] presentation times in s).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from robotap.atomic import atomic_path

# MPEG's 90 kHz clock: presentation times kept to 11 us, well inside LeRobot's 1e-4 s
# timestamp tolerance, so a real demo's jittered frame times survive the file.
_TIME_BASE = Fraction(1, 90_000)


@dataclass(frozen=True)
class Codec:
    """How one `codec` name is written: FFmpeg encoder, pixel format, options."""

    encoder: str
    pix_fmt: str
    options: dict
    lossless: bool
    about: str


CODECS = {
    "h264": Codec("libx264", "yuv420p", {"crf": "18", "preset": "veryfast"}, False,
                  "H.264 4:2:0, plays in every browser; lossy"),
    "av1": Codec("libsvtav1", "yuv420p", {"crf": "30", "g": "2"}, False,
                 "AV1 4:2:0 as LeRobot encodes it (crf 30, keyframe every 2); lossy"),
    "h264-lossless": Codec("libx264rgb", "rgb24", {"qp": "0", "preset": "veryfast"}, True,
                           "H.264 RGB at qp 0: decodes to the same pixels (FFmpeg players)"),
}


class VideoCodecError(ValueError):
    """A video that cannot be written or read; the message names the file and why."""


def _av():
    try:
        import av
    except ImportError:  # pragma: no cover - av is a base dependency; a broken env says so
        raise VideoCodecError("PyAV is missing: python3 tasks.py setup (or pip install av)"
                              ) from None
    return av


def encode_video(path: str | os.PathLike[str], frames: np.ndarray, times_s: np.ndarray,
                 codec: str = "h264") -> Path:
    """Write uint8 [T, H, W, 3] RGB `frames` to `path` (.mp4), frame k at `times_s[k]`
    (float [T], strictly increasing, s from the first frame), atomically."""
    if codec not in CODECS:
        raise VideoCodecError(f"unknown codec {codec!r}; choose from {sorted(CODECS)}")
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or not len(frames):
        raise VideoCodecError(f"{path}: expected uint8 [T, H, W, 3] frames, got "
                              f"{frames.dtype} {frames.shape}")
    t, h, w = frames.shape[:3]
    spec = CODECS[codec]
    if spec.pix_fmt == "yuv420p" and (h % 2 or w % 2):
        raise VideoCodecError(f"{path}: {codec} needs even width and height, got {w}x{h}")
    pts = np.round(np.asarray(times_s, np.float64) * _TIME_BASE.denominator).astype(np.int64)
    if pts.shape != (t,) or np.any(np.diff(pts) <= 0):
        raise VideoCodecError(f"{path}: times_s must be [T] = [{t}] and strictly increasing "
                              "(to 1/90000 s)")
    av = _av()
    path = Path(path)
    with atomic_path(path, ".mp4") as tmp, _scheduling_kept():
        # Nominal rate from the median interval; the frames' own times are what players use.
        rate = Fraction(1 / float(np.median(np.diff(times_s)))).limit_denominator(1001) if (
            t > 1) else Fraction(10)
        with av.open(str(tmp), "w", format="mp4") as container:
            stream = container.add_stream(spec.encoder, rate=rate, options=dict(spec.options))
            stream.width, stream.height, stream.pix_fmt = w, h, spec.pix_fmt
            stream.codec_context.time_base = _TIME_BASE
            for k in range(t):
                frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frames[k]),
                                                   format="rgb24")
                frame.pts, frame.time_base = int(pts[k] - pts[0]), _TIME_BASE
                container.mux(stream.encode(frame))
            container.mux(stream.encode())
    return path


@contextlib.contextmanager
def _scheduling_kept() -> Iterator[None]:
    """Run the block and give the calling thread its scheduling policy back. SVT-AV1 (the AV1
    encoder in PyAV's wheels) raises the priority of the thread that starts it to SCHED_FIFO
    99 where it is allowed to (as root): the process would then keep a real-time main
    thread, and every process it starts after would inherit it and starve the machine."""
    if not hasattr(os, "sched_getscheduler"):  # not Linux: nothing to keep
        yield
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        yield
    finally:
        if (os.sched_getscheduler(0), os.sched_getparam(0)) != (policy, param):
            os.sched_setscheduler(0, policy, param)


def decode_video(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """The frames of the first video stream of `path`: (uint8 [T, H, W, 3] RGB, float [T]
    presentation times in s)."""
    av = _av()
    path = Path(path)
    if not path.is_file():
        raise VideoCodecError(f"{path}: no such file")
    frames, times = [], []
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise VideoCodecError(f"{path}: no video stream")
            stream = container.streams.video[0]
            for frame in container.decode(stream):
                frames.append(frame.to_ndarray(format="rgb24"))
                times.append(float(frame.pts * frame.time_base) if frame.pts is not None
                             else float("nan"))
    except av.error.FFmpegError as exc:
        raise VideoCodecError(f"{path}: cannot decode ({exc})") from None
    if not frames:
        raise VideoCodecError(f"{path}: no frames could be decoded")
    return np.stack(frames), np.asarray(times)


def stream_info(path: str | os.PathLike[str]) -> dict:
    """LeRobot's `video.*` feature info of the first video stream of `path`."""
    av = _av()
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return {"video.height": stream.height, "video.width": stream.width,
                "video.codec": stream.codec_context.codec.canonical_name,
                "video.pix_fmt": stream.pix_fmt, "video.is_depth_map": False,
                "video.fps": int(round(float(stream.base_rate or stream.average_rate or 0))),
                "video.channels": 3, "has_audio": False}


__all__ = ["CODECS", "VideoCodecError", "decode_video", "encode_video", "stream_info"]
