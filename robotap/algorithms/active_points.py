"""Active point selection for one servo segment (paper Sec. "Active Point Selection",
Appendix "Extracting motion from demonstrations", hyper-parameter table).

First pass: points visible at the segment's end in enough demos (`saliency`), that move
(`is_gripper` x the 90th percentile of motion), and that end in the same image place across
demos (`cross_demo_var`). They vote for motion clusters (after dropping points whose cluster
error is not below `avg_err_removal`); clusters scoring over `multi_cluster` of the top vote
give the bank of points. Clean-up: `second_pass_saliency` on mean visibility, then the
closest-K distance filter (`closest_k`, `dist`), then at most `max_points` sampled with a seed.

`PlanThresholds` holds every threshold under the paper's name; `PRESETS` are the paper's
per-task rows; `auto_thresholds` picks each from the distribution it thresholds.
"""

from __future__ import annotations

from typing import Annotated, Literal, get_args

import msgspec
import numpy as np

MOTION_SAMPLES = 10
# A voted cluster counts as moving when at least this share of its well-seen members move
# (`is_gripper`); the gripper's own cluster has almost none.
MOVING_CLUSTER_SHARE = 0.25


class PlanThresholds(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The paper's per-task thresholds (its table's columns, in order).

    gripper_open: gripper opening that separates open from closed (task units).
    max_force: f_threshold of the force normalisation, N.
    saliency: fraction of demos in which a point must be visible at the segment's end.
    is_gripper: a point must move at least this fraction of the 90th-percentile motion.
    cross_demo_var: largest std of the final location across demos, pixels.
    avg_err_removal: largest mean squared reprojection error (x/W, y/H units) under the
        point's cluster for it to vote / be kept.
    multi_cluster: clusters whose vote share (of the top cluster's) exceeds this are merged.
    second_pass_saliency: least mean visibility over the segment (all demos, all samples).
    closest_k: K of the K-th nearest neighbour distance.
    dist: largest mean K-th nearest neighbour distance, pixels.
    max_points: at most this many points are kept (sampled at random with a seed).
    Defaults: the paper's "Lego stack" row.
    """

    gripper_open: Annotated[float, msgspec.Meta(ge=0.0)] = 0.15
    max_force: Annotated[float, msgspec.Meta(gt=0.0)] = 40.0
    saliency: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.5
    is_gripper: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 0.5
    cross_demo_var: Annotated[float, msgspec.Meta(gt=0.0)] = 30.0
    avg_err_removal: Annotated[float, msgspec.Meta(gt=0.0)] = 0.01
    multi_cluster: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.5
    second_pass_saliency: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.9
    closest_k: Annotated[int, msgspec.Meta(ge=1, le=1000)] = 3
    dist: Annotated[float, msgspec.Meta(gt=0.0)] = 30.0
    max_points: Annotated[int, msgspec.Meta(ge=1, le=100_000)] = 128


def _row(g, f, s, ig, cdv, aer, mc, sps, k, d) -> PlanThresholds:
    return PlanThresholds(g, f, s, ig, cdv, aer, mc, sps, k, d)


# The paper's table, "Summary of all of the parameters tuned while processing the demos".
PresetName = Literal["apple_on_jello", "juggling_stack", "four_object_puzzle", "lego_stack",
                     "tapir_to_robot_v2", "gluing", "gear_on_grid", "pass_butter"]

PRESETS: dict[str, PlanThresholds] = {
    "apple_on_jello": _row(0.04, 8, 0.5, 0.5, 30, 0.01, 0.5, 0.2, 4, 20),
    "juggling_stack": _row(0.13, 10, 0.4, 0.3, 20, 0.0005, 0.8, 0.5, 5, 30),
    "four_object_puzzle": _row(0.41, 40, 0.5, 0.5, 30, 0.01, 0.5, 0.7, 10, 20),
    "lego_stack": _row(0.15, 40, 0.5, 0.5, 30, 0.01, 0.5, 0.9, 3, 30),
    "tapir_to_robot_v2": _row(0.15, 40, 0.5, 0.5, 30, 0.01, 0.5, 0.9, 3, 30),
    "gluing": _row(0.13, 10, 0.4, 0.3, 20, 0.0005, 0.8, 0.5, 5, 30),
    "gear_on_grid": _row(0.41, 40, 0.5, 0.5, 30, 0.01, 0.5, 0.7, 10, 20),
    "pass_butter": _row(0.15, 10, 0.8, 0.1, 60, 0.01, 0.5, 0.5, 5, 30),
}
assert set(PRESETS) == set(get_args(PresetName)), "PresetName must name every row"


class PickedThreshold(msgspec.Struct, frozen=True):
    """What `auto` picked for one threshold, and from what.

    name: the threshold's field name; value: the value picked; method: how;
    quantity: what was thresholded; samples: how many values it saw; q10/q50/q90: their
    10th/50th/90th percentiles.
    """

    name: str
    value: float
    method: str
    quantity: str
    samples: int
    q10: float
    q50: float
    q90: float


def otsu_threshold(values: np.ndarray, log: bool = False) -> float:
    """The split of a 1-D sample that maximises the between-class variance (Otsu).

    values: [M] float; log: split log10(values) instead (for scale-like quantities, > 0).
    With fewer than 2 distinct values, returns the value itself.
    """
    x = np.asarray(values, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    if log:
        x = np.log10(x[x > 0])
    x = np.sort(x)
    if x.size < 2 or x[0] == x[-1]:
        return float(10 ** x[0] if log and x.size else (x[0] if x.size else np.nan))
    n = np.arange(1, x.size)
    csum = np.cumsum(x)[:-1]
    mean_lo = csum / n
    mean_hi = (x.sum() - csum) / (x.size - n)
    between = n * (x.size - n) * (mean_lo - mean_hi) ** 2
    distinct = x[1:] > x[:-1]  # only split between different values
    between = np.where(distinct, between, -1.0)
    i = int(np.argmax(between))
    split = 0.5 * (x[i] + x[i + 1])
    return float(10**split if log else split)


def otsu_effectiveness(values: np.ndarray, split: float) -> float:
    """Otsu's effectiveness measure: between-class over total variance of `values` [M] split
    at `split`, in [0, 1]. 2/pi (0.64) for one normal mode, 0.75 for a uniform sample, near
    1 for two well separated modes; 0 when one side is empty."""
    x = np.asarray(values, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    lo, hi = x[x < split], x[x >= split]
    if lo.size == 0 or hi.size == 0 or x.var() == 0:
        return 0.0
    return float(lo.size * hi.size / x.size**2 * (lo.mean() - hi.mean()) ** 2 / x.var())


# Above this Otsu effectiveness a sample is taken as two kinds of points (split it), below
# as one bulk with stragglers (cut the stragglers): between a uniform sample (0.75) and two
# clear modes. Measured on the sim pick_place banks: 0.87 where table points seen in a
# quarter of the frames joined the pad's cluster (mean visibility 0.24 against 0.86).
BIMODAL_EFFECTIVENESS = 0.8


def outlier_cut(values: np.ndarray, side: str, log: bool = False, spread: float = 3.0) -> float:
    """The edge of the bulk of a 1-D sample: median +- `spread` robust standard deviations.

    values: [M] float; side: "upper" (values above are outliers) or "lower"; log: on
    log10(values) (for scale-like quantities, > 0). The robust standard deviation is
    1.4826 x the median absolute deviation (the std for normal data), or the plain std where
    that is 0. For a clean-up filter
    that should drop only what does not belong to the bulk (Otsu would split the bulk itself
    when there is no second mode). NaN for an empty sample.
    """
    x = np.asarray(values, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    if log:
        x = np.log10(x[x > 0])
    if x.size == 0:
        return float("nan")
    med = float(np.median(x))
    sigma = 1.4826 * float(np.median(np.abs(x - med)))
    if sigma == 0.0:  # more than half the sample is one value (e.g. visibility 1.0)
        sigma = float(np.std(x))
    edge = med + spread * sigma if side == "upper" else med - spread * sigma
    return float(10**edge if log else edge)


def _picked(name: str, value: float, method: str, quantity: str, sample: np.ndarray) -> PickedThreshold:
    s = np.asarray(sample, dtype=np.float64).ravel()
    s = s[np.isfinite(s)]
    q = np.percentile(s, [10, 50, 90]) if s.size else np.full(3, np.nan)
    return PickedThreshold(name, float(value), method, quantity, int(s.size), *map(float, q))


def auto_gripper_open(openings: np.ndarray) -> PickedThreshold:
    """`gripper_open` from the openings of all demos' frames [M]: the Otsu split (open vs closed)."""
    value = otsu_threshold(openings)
    return _picked("gripper_open", value, "otsu", "gripper opening per frame", openings)


def auto_max_force(smoothed_force: np.ndarray) -> PickedThreshold:
    """`max_force` from |f_z| smoothed [M] over all frames: the Otsu split of contact vs free.

    Forces below it are normalised by it (so free motion stays small in f_norm); contacts
    peak above it and are normalised by their local maximum.
    """
    value = otsu_threshold(np.abs(smoothed_force))
    return _picked("max_force", max(value, 1e-6), "otsu", "smoothed |f_z| per frame, N",
                   smoothed_force)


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


def auto_thresholds(
    quantities: SegmentQuantities,
    labels: np.ndarray,
    errors: np.ndarray,
    base: PlanThresholds | None = None,
) -> tuple[PlanThresholds, list[PickedThreshold]]:
    """Pick the segment's thresholds from the distributions of what they threshold.

    The first-pass thresholds separate two kinds of points, so each is the Otsu split of its
    quantity over the points (on a log scale for the scale-like ones: motion ratio, final
    spread): `saliency`, `is_gripper`, `cross_demo_var`. `avg_err_removal` is a clean-up, so
    it is the upper edge of the bulk of the errors (`outlier_cut`). `second_pass_saliency`
    and `dist` are clean-ups of the bank, picked in `select_active_points` from the bank
    (`auto_second_pass_saliency`, `auto_dist`). `closest_k`, `multi_cluster`,
    `gripper_open`, `max_force` and `max_points` come from `base`. The report says what each
    pick saw.
    """
    base = base or PlanThresholds()
    q = quantities
    picked: list[PickedThreshold] = []

    def pick(name: str, value: float, method: str, what: str, sample: np.ndarray) -> float:
        picked.append(_picked(name, value, method, what, sample))
        return value

    saliency = pick("saliency", float(np.clip(otsu_threshold(q.end_visible_fraction), 0.05, 1.0)),
                    "otsu", "fraction of demos visible at the end", q.end_visible_fraction)
    ratio = q.motion / max(q.motion_p90, 1e-9)
    # Over the salient points only, the ones this filter acts on, and on a linear scale:
    # on log10, points with ~0 motion (hardly ever seen twice in a row, or fixed in the
    # camera up to the tracker's noise) make a mode of their own far below the rest, and
    # Otsu split it off at 0.02 of p90, keeping the fingers and a grasped object (measured
    # on the sim pick_place demos), which move 0.1-0.3 of p90 with tracker noise.
    seen = ratio[q.end_visible_fraction >= saliency]
    # Up to the field's limit, not 1: the 90th percentile is over all points, and where many
    # are tracked in few frames (short paths) the moving object's paths are 2-3x it
    # (measured: the classical tracker on the sim pick_place demos, split at 1.2-1.5).
    is_gripper = pick("is_gripper", float(np.clip(otsu_threshold(seen), 0.02, 10.0))
                      if seen.size else base.is_gripper,
                      "otsu", "motion / p90 motion (salient points)", seen)
    salient = (q.end_visible_fraction >= saliency) & (ratio >= is_gripper)
    spread = q.final_spread[salient & np.isfinite(q.final_spread)]
    cross = pick("cross_demo_var", otsu_threshold(spread + 1e-3, log=True) if spread.size else
                 base.cross_demo_var, "otsu on log10", "final-location std across demos, px",
                 spread)
    err = np.asarray(errors, dtype=np.float64)[np.asarray(labels) >= 0]
    avg_err = pick("avg_err_removal", outlier_cut(err + 1e-12, "upper", log=True) if err.size
                   else base.avg_err_removal, "median + 3 robust std of log10",
                   "mean squared reprojection error", err)
    thresholds = msgspec.structs.replace(
        base, saliency=saliency, is_gripper=is_gripper, cross_demo_var=max(cross, 1e-3),
        avg_err_removal=max(avg_err, 1e-12),
    )
    return thresholds, picked


def auto_second_pass_saliency(mean_visibility: np.ndarray) -> PickedThreshold:
    """`second_pass_saliency` from the mean visibility [M] of the bank's points. A clean-up:
    the lower edge of their bulk (drops the points seen much less than the rest), or, where
    the sample is clearly two kinds of points (`BIMODAL_EFFECTIVENESS`), the Otsu split
    between them (a cluster that also took in points of another body seen far less)."""
    x = np.asarray(mean_visibility, dtype=np.float64)
    if not x.size:
        return _picked("second_pass_saliency", 0.0, "empty bank",
                       "mean visibility over the segment (bank points)", x)
    split = otsu_threshold(x)
    if otsu_effectiveness(x, split) >= BIMODAL_EFFECTIVENESS:
        value, method = split, f"otsu (effectiveness >= {BIMODAL_EFFECTIVENESS})"
    else:
        value, method = outlier_cut(x, "lower"), "median - 3 robust std"
    return _picked("second_pass_saliency", float(np.clip(value, 0.0, 1.0)), method,
                   "mean visibility over the segment (bank points)", x)


def auto_dist(distance: np.ndarray) -> PickedThreshold:
    """`dist` from the bank's mean K-th nearest neighbour distances [M], pixels: the upper
    edge of their bulk on a log scale (drops isolated points; the scale of the point
    spacing depends on the image size and the point count, so no fixed pixel value fits)."""
    finite = np.asarray(distance, dtype=np.float64)
    finite = finite[np.isfinite(finite)]
    value = outlier_cut(finite, "upper", log=True) if finite.size else np.inf
    return _picked("dist", value, "median + 3 robust std of log10",
                   "mean K-th nearest neighbour distance, px (bank points)", finite)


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
    """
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
    counts["multi_cluster"] = int(bank.sum())
    if consistent_bank:
        # "Still" where the path was measured: visible at the end, or for most of the segment
        # (a finger point the tracker loses as the jaws close at the grasp is still for all
        # the frames before).
        still = (salient | measured) & ~moving
        scattered = np.isfinite(q.final_spread) & ~converging
        bank &= ~(still | scattered)
        counts["consistent_bank"] = int(bank.sum())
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
