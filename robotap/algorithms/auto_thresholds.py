"""An extension of the paper's Active Point Selection (algorithms/active_points.py): pick each
threshold from the distribution of the quantity it thresholds (Otsu splits for the ones that
separate two kinds of points, robust outlier cuts for the clean-ups), with a report of what
each pick saw, instead of a row of the paper's table."""

from __future__ import annotations

from typing import TYPE_CHECKING

import msgspec
import numpy as np

from robotap.algorithms.plan_thresholds import PlanThresholds

if TYPE_CHECKING:
    from robotap.algorithms.active_points import SegmentQuantities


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


def picked_threshold(name: str, value: float, method: str, quantity: str, sample: np.ndarray) -> PickedThreshold:
    s = np.asarray(sample, dtype=np.float64).ravel()
    s = s[np.isfinite(s)]
    q = np.percentile(s, [10, 50, 90]) if s.size else np.full(3, np.nan)
    return PickedThreshold(name, float(value), method, quantity, int(s.size), *map(float, q))


def auto_gripper_open(openings: np.ndarray) -> PickedThreshold:
    """`gripper_open` from the openings of all demos' frames [M]: the Otsu split (open vs closed)."""
    value = otsu_threshold(openings)
    return picked_threshold("gripper_open", value, "otsu", "gripper opening per frame", openings)


def auto_max_force(smoothed_force: np.ndarray) -> PickedThreshold:
    """`max_force` from |f_z| smoothed [M] over all frames: the Otsu split of contact vs free.

    Forces below it are normalised by it (so free motion stays small in f_norm); contacts
    peak above it and are normalised by their local maximum.
    """
    value = otsu_threshold(np.abs(smoothed_force))
    return picked_threshold("max_force", max(value, 1e-6), "otsu", "smoothed |f_z| per frame, N",
                   smoothed_force)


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
        picked.append(picked_threshold(name, value, method, what, sample))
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
        return picked_threshold("second_pass_saliency", 0.0, "empty bank",
                       "mean visibility over the segment (bank points)", x)
    split = otsu_threshold(x)
    if otsu_effectiveness(x, split) >= BIMODAL_EFFECTIVENESS:
        value, method = split, f"otsu (effectiveness >= {BIMODAL_EFFECTIVENESS})"
    else:
        value, method = outlier_cut(x, "lower"), "median - 3 robust std"
    return picked_threshold("second_pass_saliency", float(np.clip(value, 0.0, 1.0)), method,
                   "mean visibility over the segment (bank points)", x)


def auto_dist(distance: np.ndarray) -> PickedThreshold:
    """`dist` from the bank's mean K-th nearest neighbour distances [M], pixels: the upper
    edge of their bulk on a log scale (drops isolated points; the scale of the point
    spacing depends on the image size and the point count, so no fixed pixel value fits)."""
    finite = np.asarray(distance, dtype=np.float64)
    finite = finite[np.isfinite(finite)]
    value = outlier_cut(finite, "upper", log=True) if finite.size else np.inf
    return picked_threshold("dist", value, "median + 3 robust std of log10",
                   "mean K-th nearest neighbour distance, px (bank points)", finite)
