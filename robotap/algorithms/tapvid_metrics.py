"""TAP-Vid metrics (Doersch et al. 2022, as used in the TAPIR and RoboTAP papers) and the
visibility post-processing of TAPIR's outputs.

Conventions (SPEC §3, §19): query points are (t, y, x); tracks are (x, y) raster pixels, and
the published numbers assume everything is expressed at 256x256 (`rescale_tracks` first).
Occlusion flags are True where the point is occluded.

Which frames count (mask E), with q = round(query t):
- `first`: frames strictly after q (query-first protocol; earlier frames assumed occluded).
- `strided`: every frame except q.

Per threshold delta in {1, 2, 4, 8, 16} px, with `within = |pred - gt|^2 < delta^2`:
- occlusion_accuracy = #(pred_occ == gt_occ) / #E
- pts_within_delta = #(within & gt visible) / #(gt visible)      (predicted occlusion ignored)
- jaccard_delta = TP / (#gt visible + FP), TP = #(within & gt vis & pred vis),
  FP = #(pred vis & (gt occluded | not within))
- average_pts_within_thresh, average_jaccard: plain means over the five thresholds.
Sums run over E and over tracks (per video, shape [B]) or over frames only (per track, [B, N]).
An empty denominator gives NaN, as in the reference.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

QueryMode = Literal["first", "strided"]
THRESHOLDS_PX: tuple[int, ...] = (1, 2, 4, 8, 16)
EVAL_RESOLUTION: tuple[int, int] = (256, 256)  # (height, width) of the published numbers

METRIC_NAMES: tuple[str, ...] = (
    "occlusion_accuracy",
    *(f"pts_within_{d}" for d in THRESHOLDS_PX),
    *(f"jaccard_{d}" for d in THRESHOLDS_PX),
    "average_pts_within_thresh",
    "average_jaccard",
)


def evaluated_frames(query_points: np.ndarray, num_frames: int, query_mode: QueryMode) -> np.ndarray:
    """Mask E of the frames that count for each track.

    query_points: [B, N, 3] (t, y, x); only t is used, rounded to the nearest frame.
    Returns [B, N, T] bool.
    """
    if query_mode not in ("first", "strided"):
        raise ValueError(f"query_mode must be 'first' or 'strided', got {query_mode!r}")
    query_frame = np.round(np.asarray(query_points)[..., 0]).astype(np.int64)
    frames = np.arange(num_frames)
    if query_mode == "first":
        return frames[None, None, :] > query_frame[..., None]
    return frames[None, None, :] != query_frame[..., None]


def compute_tapvid_metrics(
    query_points: np.ndarray,
    gt_occluded: np.ndarray,
    gt_tracks: np.ndarray,
    pred_occluded: np.ndarray,
    pred_tracks: np.ndarray,
    query_mode: QueryMode,
    trackwise: bool = False,
) -> dict[str, np.ndarray]:
    """TAP-Vid metrics for a batch of videos.

    query_points: [B, N, 3] (t, y, x).
    gt_occluded, pred_occluded: [B, N, T] bool, True = occluded.
    gt_tracks, pred_tracks: [B, N, T, 2] (x, y) pixels, at the evaluation scale (256x256).
    trackwise: False -> each metric has shape [B] (summed over tracks and frames);
        True -> shape [B, N] (summed over frames).
    Returns {name: float64 array} for every name in `METRIC_NAMES`.
    """
    gt_occluded = np.asarray(gt_occluded, dtype=bool)
    pred_occluded = np.asarray(pred_occluded, dtype=bool)
    gt_tracks = np.asarray(gt_tracks)
    pred_tracks = np.asarray(pred_tracks)
    if gt_occluded.ndim != 3:
        raise ValueError(f"gt_occluded must be [B, N, T], got shape {gt_occluded.shape}")
    b, n, t = gt_occluded.shape
    for name, arr, shape in (
        ("query_points", np.asarray(query_points), (b, n, 3)),
        ("pred_occluded", pred_occluded, (b, n, t)),
        ("gt_tracks", gt_tracks, (b, n, t, 2)),
        ("pred_tracks", pred_tracks, (b, n, t, 2)),
    ):
        if arr.shape != shape:
            raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")

    evaluated = evaluated_frames(query_points, t, query_mode)
    axes = (2,) if trackwise else (1, 2)

    def count(mask: np.ndarray) -> np.ndarray:
        return np.sum(mask & evaluated, axis=axes)

    with np.errstate(invalid="ignore", divide="ignore"):
        metrics: dict[str, np.ndarray] = {
            "occlusion_accuracy": count(gt_occluded == pred_occluded) / count(np.ones_like(evaluated))
        }
        gt_visible = ~gt_occluded
        pred_visible = ~pred_occluded
        squared_error = np.sum(np.square(pred_tracks - gt_tracks), axis=-1)
        within_all, jaccard_all = [], []
        for delta in THRESHOLDS_PX:
            within = squared_error < np.square(delta)
            correct = within & gt_visible
            frac_within = count(correct) / count(gt_visible)
            true_positives = count(correct & pred_visible)
            false_positives = count((~gt_visible | ~within) & pred_visible)
            jaccard = true_positives / (count(gt_visible) + false_positives)
            metrics[f"pts_within_{delta}"] = frac_within
            metrics[f"jaccard_{delta}"] = jaccard
            within_all.append(frac_within)
            jaccard_all.append(jaccard)
        metrics["average_pts_within_thresh"] = np.mean(np.stack(within_all), axis=0)
        metrics["average_jaccard"] = np.mean(np.stack(jaccard_all), axis=0)
    return metrics


def visibility_score(occlusion_logits: np.ndarray, expected_dist_logits: np.ndarray) -> np.ndarray:
    """TAPIR's continuous visibility: (1 - sigmoid(occlusion)) * (1 - sigmoid(expected_dist)).

    Both logits: same shape, higher = more likely occluded / further than a few px off.
    This is the score RoboTAP's clustering keeps unthresholded. Returns float, in [0, 1].
    """
    occ = np.asarray(occlusion_logits, dtype=np.float64)
    expd = np.asarray(expected_dist_logits, dtype=np.float64)
    # 1 - sigmoid(z) == sigmoid(-z); computed this way it does not round to 0 for large z.
    return _sigmoid(-occ) * _sigmoid(-expd)


def visible_from_logits(occlusion_logits: np.ndarray, expected_dist_logits: np.ndarray) -> np.ndarray:
    """The demos' visibility rule (SPEC §13): `visibility_score > 0.5`, strict. Returns bool."""
    return visibility_score(occlusion_logits, expected_dist_logits) > 0.5


def rescale_tracks(
    tracks: np.ndarray, from_hw: tuple[int, int], to_hw: tuple[int, int] = EVAL_RESOLUTION
) -> np.ndarray:
    """Tracks [..., 2] (x, y) raster pixels of a (H, W) frame -> the same points in `to_hw`.

    A pure scale (no half-pixel term; raster coordinates make corners line up by themselves).
    """
    scale = np.array([to_hw[1] / from_hw[1], to_hw[0] / from_hw[0]], dtype=np.float64)
    return np.asarray(tracks, dtype=np.float64) * scale


def _sigmoid(z: np.ndarray) -> np.ndarray:
    out = np.empty_like(z)
    pos = z >= 0
    out[pos] = 1.0 / (1.0 + np.exp(-z[pos]))
    ez = np.exp(z[~pos])
    out[~pos] = ez / (1.0 + ez)
    return out
