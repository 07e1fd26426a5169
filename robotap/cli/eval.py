"""`robotap-eval`: TAP-Vid metrics of a tracker on a dataset in the TAP-Vid pickle format.

    robotap-eval --dataset FILE [--backend classical|tapir] [--checkpoint CKPT.npy]
                 [--query-mode first|strided] [--resize 256] [--mode online|offline]

FILE: TAP-Vid-DAVIS, TAP-Vid-RGB-Stacking, the RoboTAP dataset, or anything in that format
(see `robotap.tracking.video_io.load_tapvid_dataset`).

Protocol (as in the TAP-Vid / TAPIR evaluation): frames are resized to `--resize` x `--resize`
(256 for the published numbers; 0 keeps the native size, and tracks are rescaled to 256x256
for scoring), ground truth is scaled to those pixels, queries are
- `first`: each track's first visible point; only later frames count;
- `strided`: every visible point on frames 0, 5, 10, ...; all frames but the query's count.
Prints a table per video and the mean over videos (x100, as in papers), a progress bar on
stderr, and as its last line one JSON object with the averaged metrics.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import cv2
import numpy as np
from tqdm import tqdm

from robotap.algorithms.tapvid_metrics import (
    EVAL_RESOLUTION,
    METRIC_NAMES,
    compute_tapvid_metrics,
    rescale_tracks,
    visible_from_logits,
)
from robotap.cli.track import CliError, build_tracker, default_backend, track_video
from robotap.tracking.video_io import TapVidVideo, VideoReadError, load_tapvid_dataset

STRIDE = 5  # TAP-Vid's query stride in `strided` mode
TABLE_COLUMNS = ("average_jaccard", "average_pts_within_thresh", "occlusion_accuracy",
                 "jaccard_1", "jaccard_4", "jaccard_16", "pts_within_1", "pts_within_4")
SHORT = {"average_jaccard": "AJ", "average_pts_within_thresh": "<d_avg", "occlusion_accuracy": "OA",
         "jaccard_1": "J1", "jaccard_4": "J4", "jaccard_16": "J16", "pts_within_1": "<1",
         "pts_within_4": "<4"}


def sample_queries(
    points_px: np.ndarray, occluded: np.ndarray, query_mode: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TAP-Vid queries from ground truth.

    points_px: [N, T, 2] (x, y) pixels; occluded: [N, T] bool.
    Returns queries [M, 3] (t, y, x), and the ground truth tracks [M, T, 2] and occlusion
    [M, T] of each query (a track appears once per query in `strided` mode).
    """
    n, t = occluded.shape
    if query_mode == "first":
        has_visible = (~occluded).any(axis=1)
        rows = np.flatnonzero(has_visible)
        frames = np.argmax(~occluded[rows], axis=1)
    elif query_mode == "strided":
        rows_list, frames_list = [], []
        for q in range(0, t, STRIDE):
            visible_rows = np.flatnonzero(~occluded[:, q])
            rows_list.append(visible_rows)
            frames_list.append(np.full(visible_rows.size, q))
        rows = np.concatenate(rows_list) if rows_list else np.zeros(0, np.int64)
        frames = np.concatenate(frames_list) if frames_list else np.zeros(0, np.int64)
    else:
        raise CliError(f"unknown query mode {query_mode!r}; choose 'first' or 'strided'")
    xy = points_px[rows, frames]
    queries = np.stack([frames, xy[:, 1], xy[:, 0]], axis=-1).astype(np.float32)
    return queries, points_px[rows], occluded[rows]


def resize_frames(frames: np.ndarray, size: int) -> np.ndarray:
    """[T, H, W, 3] -> [T, size, size, 3] (area filter when shrinking); size 0: unchanged."""
    if size == 0 or frames.shape[1:3] == (size, size):
        return frames
    shrink = size < frames.shape[1] or size < frames.shape[2]
    interpolation = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    return np.stack([cv2.resize(f, (size, size), interpolation=interpolation) for f in frames])


def evaluate_video(tracker, video: TapVidVideo, query_mode: str, resize: int, mode: str,
                   progress=None) -> tuple[dict[str, float], int, float]:
    """Metrics of one video (as fractions), the number of queries, and tracking seconds."""
    frames = resize_frames(video.frames, resize)
    h, w = frames.shape[1:3]
    points_px = video.points * np.array([w, h], np.float64)
    queries, gt_tracks, gt_occluded = sample_queries(points_px, video.occluded, query_mode)
    if queries.shape[0] == 0:
        return {name: float("nan") for name in METRIC_NAMES}, 0, 0.0
    start = time.perf_counter()
    tracks, occ, expd = track_video(tracker, frames, queries, mode, progress)
    seconds = time.perf_counter() - start
    pred_occluded = ~visible_from_logits(occ, expd)
    # Scored at 256x256 whatever size was tracked (only the queries' t is used by the metrics).
    metrics = compute_tapvid_metrics(
        queries[None], gt_occluded[None], rescale_tracks(gt_tracks, (h, w))[None],
        pred_occluded[None], rescale_tracks(tracks, (h, w))[None], query_mode)
    return {name: float(value[0]) for name, value in metrics.items()}, queries.shape[0], seconds


def format_row(name: str, frames: int, queries: int | None, metrics: dict[str, float]) -> str:
    cells = "".join(f"{100 * metrics[c]:>8.1f}" for c in TABLE_COLUMNS)
    count = "" if queries is None else str(queries)
    return f"{name[:24]:<24}{frames:>7}{count:>8}{cells}"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="robotap-eval", description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", required=True, help="TAP-Vid pickle")
    parser.add_argument("--backend", choices=("classical", "tapir"), default=None,
                        help="default: tapir with --checkpoint, else classical")
    parser.add_argument("--checkpoint", default=None, help="TAPIR checkpoint .npy")
    parser.add_argument("--variant", default=None, help="tapir variant, overriding the file name")
    parser.add_argument("--query-mode", choices=("first", "strided"), default="first")
    parser.add_argument("--resize", type=int, default=EVAL_RESOLUTION[0],
                        help="square size frames are resized to before tracking (0: native)")
    parser.add_argument("--mode", choices=("online", "offline"), default="online")
    parser.add_argument("--max-videos", type=int, default=None, help="evaluate only the first K")
    args = parser.parse_args(argv)
    if args.resize < 0 or (args.resize and args.resize % 8):
        parser.error(f"--resize must be 0 or a positive multiple of 8, got {args.resize}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        backend = default_backend(args.backend, args.checkpoint)
        try:
            videos = load_tapvid_dataset(args.dataset)
        except VideoReadError as e:
            raise CliError(f"--dataset {e}") from e
        if args.max_videos is not None:
            videos = videos[: max(args.max_videos, 0)]
        tracker = build_tracker(backend, args.checkpoint, args.variant)
        header = f"{'video':<24}{'frames':>7}{'queries':>8}" + "".join(
            f"{SHORT[c]:>8}" for c in TABLE_COLUMNS)
        rows, per_video, total_frames, total_seconds = [], [], 0, 0.0
        with tqdm(total=sum(v.frames.shape[0] for v in videos), unit="frame",
                  desc="robotap-eval", file=sys.stderr, leave=False) as bar:
            for video in videos:
                metrics, num_queries, seconds = evaluate_video(
                    tracker, video, args.query_mode, args.resize, args.mode, bar.update)
                rows.append(format_row(video.name, video.frames.shape[0], num_queries, metrics))
                if num_queries:
                    per_video.append(metrics)
                    total_frames += video.frames.shape[0]
                    total_seconds += seconds
                bar.set_postfix(AJ=f"{100 * metrics['average_jaccard']:.1f}")
    except CliError as e:
        print(f"robotap-eval: {e}", file=sys.stderr)
        return 2
    if not per_video:
        print("robotap-eval: no video has a visible ground-truth point to query", file=sys.stderr)
        return 2
    mean = {name: float(np.nanmean([m[name] for m in per_video])) for name in METRIC_NAMES}
    print(f"TAP-Vid metrics x100, {backend} ({args.mode}), query mode {args.query_mode}, "
          f"resize {args.resize or 'native'}")
    print(header)
    for row in rows:
        print(row)
    print("-" * len(header))
    print(format_row(f"mean of {len(per_video)} videos", total_frames, None, mean))
    summary = {
        "eval": "tapvid", "dataset": str(args.dataset), "backend": backend, "mode": args.mode,
        "query_mode": args.query_mode, "resize": args.resize, "videos": len(per_video),
        **{name: round(100 * value, 4) for name, value in mean.items()},
        "seconds_per_frame": round(total_seconds / max(total_frames, 1), 6),
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
