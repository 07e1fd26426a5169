"""`robotap-track`: track query points through a video with TAPIR or the classical tracker.

    robotap-track --checkpoint CKPT.npy --video V --queries Q --mode online|offline --out OUT.npz
                  [--backend tapir|classical] [--variant NAME]

V: an .mp4 (anything OpenCV decodes) or a .npy/.npz uint8 [T, H, W, 3] RGB array.
Q: a .npy [N, 3] of (t, y, x), t a frame index, y and x raster pixels of V.
OUT.npz: `tracks` [N, T, 2] float32 (x, y) raster pixels of V, `occlusion_logits` [N, T],
`expected_dist_logits` [N, T] float32, `visible` [N, T] bool
(= (1 - sigmoid(occ)) (1 - sigmoid(expd)) > 0.5, TAPIR's rule), `queries` [N, 3].

Backend: `tapir` when --checkpoint is given, else `classical` (no weights; logits derived from
its visibility, see `robotap.tracking.classical.logits_from_visibility`).

What a backend must offer beyond `robotap.tracking.protocol.Tracker` (duck-typed):
- `--mode offline`: `track_offline(frames, queries) -> (tracks [N, T, 2], occlusion_logits
  [N, T], expected_dist_logits [N, T])`.
- `--mode online` uses `query_features` + `set_queries` + per frame `step_logits(frame) ->
  (points [N, 2], occlusion_logits [N], expected_dist_logits [N])`, or `step_with_logits(frame)
  -> (points, visibility, occlusion_logits, expected_dist_logits)`, if the backend has one,
  else `step` (logits then derived from its visibility as for classical).
- `--backend tapir` builds its tracker with `robotap.tracking.tapir_backend.load_tracker(
  checkpoint, variant=None)` or `TapirTracker.from_checkpoint(checkpoint, variant=None)`.
  A relative --checkpoint that does not exist here is looked for in the default checkpoint
  folder (`robotap.tracking.factory.DEFAULT_CHECKPOINT_DIR`, ~/.cache/robotap/checkpoints).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from robotap.algorithms.tapvid_metrics import visible_from_logits
from robotap.atomic import atomic_path
from robotap.tracking.classical import ClassicalTracker, logits_from_visibility
from robotap.tracking.protocol import LogitTracker, OfflineTracker, Tracker
from robotap.tracking.video_io import VideoReadError, read_video

TAPIR_MODULE = "robotap.tracking.tapir_backend"


class CliError(Exception):
    """A user-facing failure: printed as one line, exit status 2."""


def build_tracker(backend: str, checkpoint: str | None, variant: str | None = None) -> Tracker:
    """The tracker for `backend` ('classical' or 'tapir'); tapir needs `checkpoint`."""
    if backend == "classical":
        return ClassicalTracker()
    if backend != "tapir":
        raise CliError(f"unknown backend {backend!r}; choose 'tapir' or 'classical'")
    if checkpoint is None:
        raise CliError("--backend tapir needs --checkpoint CKPT.npy (or use --backend classical)")
    path = resolve_checkpoint(checkpoint)
    try:
        module = importlib.import_module(TAPIR_MODULE)
    except ModuleNotFoundError as e:
        if e.name and TAPIR_MODULE.startswith(e.name):
            raise CliError(
                f"the tapir backend is not available in this installation ({TAPIR_MODULE} "
                "is missing); use --backend classical"
            ) from e
        raise
    factory: Callable[..., Tracker] | None = getattr(module, "load_tracker", None)
    if factory is None and hasattr(module, "TapirTracker"):
        factory = getattr(module.TapirTracker, "from_checkpoint", None)
    if factory is None:
        raise CliError(f"{TAPIR_MODULE} offers neither load_tracker() nor TapirTracker.from_checkpoint()")
    return factory(path, variant=variant)


def resolve_checkpoint(checkpoint: str) -> Path:
    """`checkpoint` as given, or (relative and absent) under the default checkpoint folder."""
    path = Path(checkpoint).expanduser()
    if path.is_file():
        return path
    tried = [str(path)]
    if not path.is_absolute():
        try:
            from robotap.tracking import factory
        except ImportError:
            factory = None
        if factory is not None:
            candidate = Path(factory.DEFAULT_CHECKPOINT_DIR) / path
            if candidate.is_file():
                return candidate
            tried.append(str(candidate))
    raise CliError(f"--checkpoint {checkpoint}: no such file (looked at {', '.join(tried)})")


def track_video(
    tracker: Tracker, frames: np.ndarray, queries: np.ndarray, mode: str,
    progress: Callable[[int], None] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run `tracker` over `frames` [T, H, W, 3] for `queries` [N, 3] (t, y, x).

    mode 'online': query features, then one step per frame from frame 0 (points are reported
    on every frame, also before their query frame). 'offline': the backend's `track_offline`.
    Returns tracks [N, T, 2] float32 (x, y) raster px, occlusion_logits [N, T],
    expected_dist_logits [N, T] float32. `progress(k)` is called after every k frames.
    """
    if mode == "offline":
        if not isinstance(tracker, OfflineTracker):
            raise CliError(f"backend {tracker.name!r} has no offline mode; use --mode online")
        tracks, occ, expd = tracker.track_offline(frames, queries)
        if progress is not None:
            progress(frames.shape[0])
    elif mode == "online":
        tracker.set_queries(tracker.query_features(frames, queries))
        with_logits = isinstance(tracker, LogitTracker)
        points, occ_list, expd_list = [], [], []
        for frame in frames:
            if with_logits:
                p, o, e = tracker.step_logits(frame)
            else:
                p, visibility = tracker.step(frame)
                o, e = logits_from_visibility(visibility)
            points.append(np.asarray(p))
            occ_list.append(np.asarray(o))
            expd_list.append(np.asarray(e))
            if progress is not None:
                progress(1)
        tracks, occ, expd = np.stack(points, 1), np.stack(occ_list, 1), np.stack(expd_list, 1)
    else:
        raise CliError(f"unknown mode {mode!r}; choose 'online' or 'offline'")
    n, t = queries.shape[0], frames.shape[0]
    tracks = np.asarray(tracks, np.float32)
    occ = np.asarray(occ, np.float32)
    expd = np.asarray(expd, np.float32)
    if tracks.shape != (n, t, 2) or occ.shape != (n, t) or expd.shape != (n, t):
        raise RuntimeError(
            f"backend {tracker.name!r} returned tracks {tracks.shape}, occlusion {occ.shape}, "
            f"expected_dist {expd.shape}; expected ({n}, {t}, 2), ({n}, {t}), ({n}, {t})"
        )
    return tracks, occ, expd


def load_queries(path: str | os.PathLike[str], frames_shape: tuple[int, ...]) -> np.ndarray:
    """Queries [N, 3] float32 (t, y, x) from a .npy, checked against the video [T, H, W, 3]."""
    path = Path(path)
    if not path.is_file():
        raise CliError(f"--queries {path}: no such file")
    try:
        queries = np.load(path, allow_pickle=False)
    except ValueError as e:
        raise CliError(f"--queries {path}: not a plain .npy array ({e})") from e
    if queries.ndim != 2 or queries.shape[1] != 3 or queries.shape[0] == 0:
        raise CliError(f"--queries {path}: expected shape [N, 3] (t, y, x) with N >= 1, got {queries.shape}")
    if not np.issubdtype(queries.dtype, np.number):
        raise CliError(f"--queries {path}: expected numbers, got dtype {queries.dtype}")
    queries = queries.astype(np.float32)
    t, h, w = frames_shape[:3]
    for i, (qt, qy, qx) in enumerate(queries):
        if not np.isfinite([qt, qy, qx]).all():
            raise CliError(f"--queries {path}: row {i} {queries[i].tolist()} is not finite")
        if not 0 <= round(float(qt)) < t:
            raise CliError(f"--queries {path}: row {i} frame t={qt} outside the video's 0..{t - 1}")
        if not (0 <= qy <= h and 0 <= qx <= w):
            raise CliError(f"--queries {path}: row {i} (y={qy}, x={qx}) outside the {h}x{w} frame")
    return queries


def write_tracks(path: str | os.PathLike[str], queries: np.ndarray, tracks: np.ndarray,
                 occlusion_logits: np.ndarray, expected_dist_logits: np.ndarray) -> None:
    """Write OUT.npz (see module docstring), atomically."""
    path = Path(path)
    if not path.parent.is_dir():
        raise CliError(f"--out {path}: folder {path.parent} does not exist")
    with atomic_path(path, ".npz") as tmp, open(tmp, "wb") as f:
        np.savez(f, tracks=tracks, occlusion_logits=occlusion_logits,
                 expected_dist_logits=expected_dist_logits,
                 visible=visible_from_logits(occlusion_logits, expected_dist_logits),
                 queries=queries)


def default_backend(backend: str | None, checkpoint: str | None) -> str:
    return backend if backend is not None else ("tapir" if checkpoint else "classical")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="robotap-track", description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", help="TAPIR checkpoint .npy (needed for --backend tapir)")
    parser.add_argument("--video", required=True, help=".mp4, or .npy/.npz uint8 [T, H, W, 3]")
    parser.add_argument("--queries", required=True, help=".npy [N, 3] (t, y, x) pixels")
    parser.add_argument("--mode", choices=("online", "offline"), default="online")
    parser.add_argument("--out", required=True, help="output .npz")
    parser.add_argument("--backend", choices=("tapir", "classical"), default=None,
                        help="default: tapir with --checkpoint, else classical")
    parser.add_argument("--variant", default=None, help="tapir variant, overriding the file name")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        backend = default_backend(args.backend, args.checkpoint)
        try:
            frames = read_video(args.video)
        except VideoReadError as e:
            raise CliError(f"--video {e}") from e
        queries = load_queries(args.queries, frames.shape)
        tracker = build_tracker(backend, args.checkpoint, args.variant)
        tracks, occ, expd = track_video(tracker, frames, queries, args.mode)
        write_tracks(args.out, queries, tracks, occ, expd)
    except CliError as e:
        print(f"robotap-track: {e}", file=sys.stderr)
        return 2
    visible = visible_from_logits(occ, expd)
    print(f"robotap-track: {queries.shape[0]} points x {frames.shape[0]} frames ({backend}, "
          f"{args.mode}); visible {visible.mean():.1%} of point-frames -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
