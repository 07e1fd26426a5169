"""Active point selection for one servo segment (paper Sec. "Active Point Selection",
Appendix "Extracting motion from demonstrations", hyper-parameter table).

First pass: points visible at the segment's end in enough demos (`saliency`), that move
(`is_gripper` x the 90th percentile of motion), and that end in the same image place across
demos (`cross_demo_var`). They vote for motion clusters (after dropping points whose cluster
error is not below `avg_err_removal`); clusters scoring over `multi_cluster` of the top vote
give the bank of points. Clean-up: `second_pass_saliency` on mean visibility, then the
closest-K distance filter (`closest_k`, `dist`), then at most `max_points` sampled with a seed.

The thresholds and the paper's per-task rows are `plan_thresholds`; `auto_thresholds` (an
extension) picks each from the distribution it thresholds.
"""

from __future__ import annotations

from typing import Literal

import msgspec
import numpy as np

from robotap.algorithms.auto_thresholds import (
    PickedThreshold,
    auto_dist,
    auto_second_pass_saliency,
    auto_thresholds,
)
from robotap.algorithms.plan_thresholds import PlanThresholds
from robotap.algorithms.rigid_bank import rigid_with_anchors

MOTION_SAMPLES = 10
# A voted cluster counts as moving when at least this share of its well-seen members move
# (`is_gripper`); the gripper's own cluster has almost none.
MOVING_CLUSTER_SHARE = 0.25


class SegmentQuantities(msgspec.Struct, frozen=True):
    """The per-point quantities the selection thresholds, for one segment ([N] each).

    end_visible_fraction: fraction of demos with the point visible at the last sample.
    motion: median over demos of the path length over the segment (through at most 11 evenly
        spaced samples), pixels. The median, not the mean: one tracker outlier (a point
        reported somewhere random for a frame) adds two jumps across the image to one demo's
        path, and with a mean a point fixed in the wrist camera (the fingers, a grasped
        object) then "moves" as much as the scene does.
    motion_p90: the 90th percentile of `motion` over points.
    final_spread: std of the final location across the demos where it is visible at the end
        (sqrt of the summed x and y variances), pixels; inf with fewer than 2 such demos.
    mean_visibility: mean visibility over all demos and samples.
    """

    end_visible_fraction: np.ndarray
    motion: np.ndarray
    motion_p90: float
    final_spread: np.ndarray
    mean_visibility: np.ndarray


def segment_quantities(tracks: np.ndarray, visible: np.ndarray) -> SegmentQuantities:
    """Quantities of a segment from aligned tracks.

    tracks: [D, N, L, 2] float, pixels (x, y): each demo's tracks at the segment's L aligned
    samples; visible: [D, N, L] bool.
    """
    tracks = np.asarray(tracks, dtype=np.float64)
    visible = np.asarray(visible, dtype=bool)
    if tracks.ndim != 4 or tracks.shape[-1] != 2 or visible.shape != tracks.shape[:3]:
        raise ValueError(
            f"tracks must be [D, N, L, 2] and visible [D, N, L]; got {tracks.shape} and "
            f"{visible.shape}"
        )
    num_demos = tracks.shape[0]
    end_vis = visible[:, :, -1]
    # Path length over at most MOTION_SAMPLES + 1 evenly spaced samples: summed over every
    # sample, pixel noise alone would add ~1 px per sample and static points would "move".
    coarse = np.unique(np.linspace(0, tracks.shape[2] - 1, MOTION_SAMPLES + 1).astype(int))
    step = np.linalg.norm(np.diff(tracks[:, :, coarse], axis=2), axis=-1)
    both = visible[:, :, coarse][:, :, 1:] & visible[:, :, coarse][:, :, :-1]
    motion = np.median((step * both).sum(2), axis=0)
    final = tracks[:, :, -1]  # [D, N, 2]
    count = end_vis.sum(0)
    w = end_vis[..., None].astype(np.float64)
    mean = (final * w).sum(0) / np.maximum(count, 1)[:, None]
    var = (((final - mean) ** 2) * w).sum(0) / np.maximum(count, 1)[:, None]
    spread = np.sqrt(var.sum(1))
    if num_demos > 1:
        spread = np.where(count >= 2, spread, np.inf)
    return SegmentQuantities(
        end_visible_fraction=end_vis.mean(0),
        motion=motion,
        motion_p90=float(np.percentile(motion, 90)),
        final_spread=spread,
        mean_visibility=visible.mean((0, 2)),
    )


class ActivePointSelection(msgspec.Struct, frozen=True):
    """Result of `select_active_points`.

    indices: [M] int, the selected points (sorted), M <= max_points.
    candidates: [N] bool, the first-pass active candidates (a & b & c).
    clusters: the cluster ids the candidates voted in.
    counts: how many points survived each step, in order.
    thresholds: the thresholds used; picked: what `auto` chose (empty for presets).
    """

    indices: np.ndarray
    candidates: np.ndarray
    clusters: list[int]
    counts: dict[str, int]
    thresholds: PlanThresholds
    picked: list[PickedThreshold]


def closest_k_distance(
    tracks: np.ndarray, visible: np.ndarray, k: int, max_samples: int = 50
) -> np.ndarray:
    """Mean over visible (demo, sample) of each point's distance to its K-th nearest point.

    tracks: [D, M, L, 2] px; visible: [D, M, L] bool. Only points visible at the same sample
    count as neighbours; samples with fewer than K other visible points are skipped. At most
    `max_samples` samples per demo (evenly spaced) are used. Returns [M] (inf if never
    measurable).
    """
    d, m, length, _ = tracks.shape
    total = np.zeros(m)
    count = np.zeros(m)
    for s in np.unique(np.linspace(0, length - 1, min(max_samples, length)).astype(int)):
        for demo in range(d):
            on = np.flatnonzero(visible[demo, :, s])
            if on.size <= k:
                continue
            p = tracks[demo, on, s]
            dist = np.linalg.norm(p[:, None] - p[None], axis=-1)
            kth = np.partition(dist, k, axis=1)[:, k]  # index 0 is the point itself
            total[on] += kth
            count[on] += 1
    return np.where(count > 0, total / np.maximum(count, 1), np.inf)


def select_active_points(
    tracks: np.ndarray,
    visible: np.ndarray,
    labels: np.ndarray,
    errors: np.ndarray,
    thresholds: PlanThresholds | str = "auto",
    seed: int = 0,
    consistent_bank: bool = False,
    rigid_bank_px: float = 0.0,
    bank_from: Literal["clusters", "candidates"] = "clusters",
) -> ActivePointSelection:
    """The active points of one servo segment.

    tracks: [D, N, L, 2] float, pixels (x, y), each demo's tracks of the N points at the
        segment's L aligned samples; visible: [D, N, L] bool.
    labels: [N] int, motion cluster per point (-1 = unassigned); errors: [N] float, mean
        squared reprojection error under its cluster (`ClusterResult.errors`).
    thresholds: a `PlanThresholds` (e.g. a `PRESETS` row) or "auto".
    seed: for the final random subsampling (the same seed gives the same points).
    consistent_bank: an extension. Drop bank points that the first pass measured and
        contradicted: visible at the end in `saliency` of the demos, or in most of the
        segment, but not moving (the gripper, a held object), or seen at the end in two or
        more demos at places further apart than `cross_demo_var` (the table around a target
        that moves between demos).
        The bank is there to add the points the first pass could not judge (unseen at the
        end, far-away views); a cluster that also holds part of the gripper or of the table,
        as motion clustering gives when they share the object's motion for much of the demos,
        otherwise brings those along.
    rigid_bank_px: an extension, 0 = off (the paper). Keep only the bank points whose places,
        carried into the segment's end view by the similarity that takes the first-pass
        candidates there, agree across the demos within this many pixels
        (`rigid_bank.rigid_with_anchors`): the points on the candidates' object. A target
        that never moves shares its motion cluster with the table it stands on; the demos
        put it at different places on that table. Not applied with fewer than
        `rigid_bank.MIN_ANCHORS` candidates.
    bank_from: "clusters" (the paper): the bank is every clean point of the voted clusters;
        "candidates", an extension: the first-pass candidates themselves (clean ones), with
        no cluster around them. Where a static target shares its cluster with the static
        background (press_slide's board, which the classical tracker sees as the table's
        cluster), the voted cluster is mostly background, and the candidates, which the demos
        agree end at one image place, are the target.
    """
    if bank_from not in ("clusters", "candidates"):
        raise ValueError(f"bank_from must be 'clusters' or 'candidates', not {bank_from!r}")
    labels = np.asarray(labels)
    errors = np.asarray(errors, dtype=np.float64)
    q = segment_quantities(tracks, visible)
    n = labels.shape[0]
    if q.motion.shape[0] != n or errors.shape != (n,):
        raise ValueError(
            f"labels [{n}] and errors {errors.shape} must match the tracks' N = {q.motion.shape[0]}"
        )
    picked: list[PickedThreshold] = []
    auto = isinstance(thresholds, str)
    if auto:
        if thresholds != "auto":
            raise ValueError(f"thresholds must be a PlanThresholds or 'auto'; got {thresholds!r}")
        thresholds, picked = auto_thresholds(q, labels, errors)
    t = thresholds
    counts: dict[str, int] = {"points": n}
    salient = q.end_visible_fraction >= t.saliency
    counts["saliency"] = int(salient.sum())
    moving = q.motion >= t.is_gripper * q.motion_p90
    counts["is_gripper"] = int((salient & moving).sum())
    converging = q.final_spread < t.cross_demo_var
    candidates = salient & moving & converging
    counts["cross_demo_var"] = int(candidates.sum())

    clean = (labels >= 0) & np.isfinite(errors) & (errors < t.avg_err_removal)
    counts["avg_err_removal"] = int(clean.sum())
    voters = candidates & clean
    clusters: list[int] = []
    # Points seen for most of the segment: their path length says whether they move (a point
    # seen in a few frames has a path near 0 whether or not it moves).
    measured = q.mean_visibility >= 0.5
    if voters.any():
        ids, votes = np.unique(labels[voters], return_counts=True)
        score = votes / votes.max()
        # Clusters that do not move are the gripper / grasped objects (main text). Judged on
        # the measured members, by the share that moves, not the average: clustering joins
        # the fingers to the object they will hold (stack: 72 block points with 99 finger
        # points), and the object's cluster must still count.
        for cid, sc in zip(ids, score, strict=True):
            members = clean & (labels == cid)
            if (sc > t.multi_cluster or sc == 1.0) and members.any():
                judged = members & measured if (members & measured).any() else members
                if np.mean(moving[judged]) >= MOVING_CLUSTER_SHARE:
                    clusters.append(int(cid))
    bank = clean & np.isin(labels, clusters)
    counts["multi_cluster"] = int(bank.sum())  # kept with "candidates": what it replaces
    if bank_from == "candidates":
        bank = voters.copy()
        counts["candidates_bank"] = int(bank.sum())
    if consistent_bank:
        # "Still" where the path was measured: visible at the end, or for most of the segment
        # (a finger point the tracker loses as the jaws close at the grasp is still for all
        # the frames before).
        still = (salient | measured) & ~moving
        scattered = np.isfinite(q.final_spread) & ~converging
        bank &= ~(still | scattered)
        counts["consistent_bank"] = int(bank.sum())
    if rigid_bank_px > 0:
        rigid = rigid_with_anchors(tracks, visible, np.flatnonzero(candidates), rigid_bank_px)
        if rigid is not None:
            bank &= rigid
            counts["rigid_bank"] = int(bank.sum())
    if auto:
        picked.append(auto_second_pass_saliency(q.mean_visibility[bank]))
        t = msgspec.structs.replace(t, second_pass_saliency=picked[-1].value)
    bank &= q.mean_visibility >= t.second_pass_saliency
    counts["second_pass_saliency"] = int(bank.sum())
    members = np.flatnonzero(bank)
    if members.size:
        near = closest_k_distance(
            np.asarray(tracks)[:, members], np.asarray(visible)[:, members], t.closest_k
        )
        if auto:
            picked.append(auto_dist(near))
            t = msgspec.structs.replace(t, dist=max(picked[-1].value, 1e-3))
        members = members[near <= t.dist]
    counts["dist"] = int(members.size)
    if members.size > t.max_points:
        rng = np.random.default_rng(seed)
        members = np.sort(rng.choice(members, t.max_points, replace=False))
    counts["selected"] = int(members.size)
    return ActivePointSelection(
        indices=members.astype(np.int64), candidates=candidates, clusters=clusters,
        counts=counts, thresholds=t, picked=picked,
    )
