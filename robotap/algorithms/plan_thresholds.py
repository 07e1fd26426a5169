"""The thresholds of the paper's Active Point Selection, under the paper's names, and its
per-task rows (the hyper-parameter table, "Summary of all of the parameters tuned while
processing the demos"). `gripper_open` and `max_force` are kept as the table prints them; the
planner segments demos with `[planning] gripper_open` / `max_force`, in its own units."""

from __future__ import annotations

from typing import Annotated, Literal, get_args

import msgspec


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
