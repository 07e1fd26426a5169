"""Active point selection on generated multi-demo servo segments."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from robotap.algorithms.active_points import (
    closest_k_distance,
    segment_quantities,
    select_active_points,
)
from robotap.algorithms.auto_thresholds import (
    BIMODAL_EFFECTIVENESS,
    auto_second_pass_saliency,
    otsu_effectiveness,
    otsu_threshold,
    outlier_cut,
)
from robotap.algorithms.plan_thresholds import PRESETS, PlanThresholds
from robotap.algorithms.synthetic_scenes import TARGET_BODY, make_servo_demos


def _cluster_output(labels: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Clustering-like labels and errors: the truth, with 5 % badly fitting points."""
    rng = np.random.default_rng(seed)
    errors = rng.uniform(5e-5, 2e-4, labels.size)
    errors[rng.random(labels.size) < 0.05] = 0.05
    return labels.copy(), errors


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("thresholds", ["lego_stack", "gear_on_grid", "auto"])
def test_selection_picks_the_target(seed, thresholds):
    demos = make_servo_demos(4, 600, 60, seed)
    labels, errors = _cluster_output(demos.labels, seed)
    chosen = PRESETS[thresholds] if thresholds != "auto" else "auto"
    result = select_active_points(demos.tracks, demos.visible, labels, errors, chosen, seed=0)
    on_target = np.mean(demos.labels[result.indices] == TARGET_BODY)
    assert 100 <= result.indices.size <= 128  # ~170 target points survive, <= 128 sampled
    assert on_target >= 0.9
    assert result.clusters == [TARGET_BODY]
    assert np.all(errors[result.indices] < result.thresholds.avg_err_removal)
    if thresholds == "auto":
        names = {p.name for p in result.picked}
        assert {"saliency", "is_gripper", "cross_demo_var", "avg_err_removal",
                "second_pass_saliency"} <= names
        # The error split falls between the good fits (~1e-4) and the bad ones (0.05).
        assert 2e-4 < result.thresholds.avg_err_removal < 0.05
    else:
        assert result.picked == []


def test_each_filter_bites():
    demos = make_servo_demos(4, 600, 60, 0)
    labels, errors = _cluster_output(demos.labels, 0)
    base = PRESETS["lego_stack"]
    q = segment_quantities(demos.tracks, demos.visible)
    # The gripper (static in the image) is never a candidate; the table ends elsewhere.
    result = select_active_points(demos.tracks, demos.visible, labels, errors, base)
    assert not result.candidates[demos.labels == 0].any()
    assert result.candidates[demos.labels == 2].mean() < 0.05
    assert np.median(q.final_spread[demos.labels == TARGET_BODY]) < 3.0
    # No point converges below 0.1 px: nothing survives the cross-demo filter.
    tight = msgspec.structs.replace(base, cross_demo_var=0.1)
    assert select_active_points(demos.tracks, demos.visible, labels, errors, tight).indices.size == 0
    # All errors above the removal threshold: no votes, no points.
    none = select_active_points(demos.tracks, demos.visible, labels, np.full(600, 1.0), base)
    assert none.indices.size == 0 and none.clusters == []
    # A tiny distance limit removes everyone in the closest-K filter.
    near = msgspec.structs.replace(base, dist=0.01)
    out = select_active_points(demos.tracks, demos.visible, labels, errors, near)
    assert out.counts["second_pass_saliency"] > 100 and out.counts["dist"] == 0


def test_sampling_is_reproducible_and_capped():
    demos = make_servo_demos(4, 600, 60, 3)
    labels, errors = _cluster_output(demos.labels, 3)
    few = msgspec.structs.replace(PRESETS["lego_stack"], max_points=40)
    a = select_active_points(demos.tracks, demos.visible, labels, errors, few, seed=5)
    b = select_active_points(demos.tracks, demos.visible, labels, errors, few, seed=5)
    c = select_active_points(demos.tracks, demos.visible, labels, errors, few, seed=6)
    assert a.indices.size == 40
    np.testing.assert_array_equal(a.indices, b.indices)
    assert not np.array_equal(a.indices, c.indices)


def test_closest_k_distance_on_a_grid():
    grid = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0)), -1).reshape(-1, 2) * 10
    tracks = np.repeat(grid[None, :, None], 3, axis=2)  # [1, 25, 3, 2], static
    visible = np.ones((1, 25, 3), bool)
    centre = 12  # (20, 20): 4 neighbours at 10 px, 4 at 14.1 px
    d = closest_k_distance(tracks, visible, k=4)
    assert d[centre] == pytest.approx(10.0)
    assert closest_k_distance(tracks, visible, k=5)[centre] == pytest.approx(np.sqrt(200))


def test_otsu_and_validation():
    values = np.r_[np.full(50, 0.02), np.full(30, 0.08)]
    assert 0.02 < otsu_threshold(values) < 0.08
    assert otsu_threshold(np.r_[np.full(10, 1e-4), np.full(10, 1e-1)], log=True) == pytest.approx(
        10**-2.5
    )
    with pytest.raises(ValueError, match="labels"):
        select_active_points(np.zeros((2, 5, 4, 2)), np.ones((2, 5, 4), bool), np.zeros(3),
                             np.zeros(3), PlanThresholds())
    with pytest.raises(msgspec.ValidationError, match="saliency"):
        msgspec.convert({"saliency": 1.5}, PlanThresholds)
    with pytest.raises(msgspec.ValidationError, match="unknown"):
        msgspec.convert({"saliencyy": 0.5}, PlanThresholds)
    assert PRESETS["juggling_stack"].avg_err_removal == 0.0005
    assert PRESETS["pass_butter"].cross_demo_var == 60


def test_outlier_cut_marks_the_edge_of_the_bulk():
    rng = np.random.default_rng(0)
    values = np.r_[rng.normal(5.0, 1.0, 2000), np.full(40, 30.0)]
    # median +- 3 robust std of N(5, 1): 2 and 8, whatever the 2 % of outliers at 30.
    assert outlier_cut(values, "upper") == pytest.approx(8.0, abs=0.2)
    assert outlier_cut(values, "lower") == pytest.approx(2.0, abs=0.2)
    scale = np.r_[10 ** rng.normal(-4, 0.1, 500), np.full(10, 0.05)]
    assert outlier_cut(scale, "upper", log=True) == pytest.approx(10**-3.7, rel=0.15)
    assert np.isnan(outlier_cut(np.array([]), "upper"))
    # Most points always visible (no spread about the median): the std sets the width, so a
    # point visible 90 % of the time is not cut.
    visibility = np.r_[np.ones(80), np.full(20, 0.9)]
    assert 0.8 < outlier_cut(visibility, "lower") < 0.9


def test_motion_is_not_made_by_one_outlier_demo():
    # A point fixed in the camera in 5 demos; in one demo the tracker puts it 300 px away
    # for one sample. The median over demos keeps its motion at 0 (a mean gives 100 px).
    tracks = np.full((5, 2, 11, 2), 100.0)
    tracks[:, 1, :, 0] += np.linspace(0, 200, 11)  # a second point that moves 200 px
    tracks[2, 0, 5] = [400.0, 100.0]
    q = segment_quantities(tracks, np.ones((5, 2, 11), bool))
    np.testing.assert_allclose(q.motion, [0.0, 200.0])


@pytest.mark.parametrize("seed", [0, 1])
def test_auto_drops_points_fixed_in_the_camera_despite_tracker_outliers(seed):
    # As the oracle tracker does: 1 % of observations somewhere random. The gripper's points
    # then have motion 0.1-0.3 of p90 in some demos; auto must still split them off.
    demos = make_servo_demos(6, 600, 60, seed)
    rng = np.random.default_rng(seed)
    tracks = demos.tracks.copy()
    out = rng.random(tracks.shape[:3]) < 0.01
    tracks[out] = rng.uniform(0, 256, (int(out.sum()), 2))
    labels, errors = _cluster_output(demos.labels, seed)
    result = select_active_points(tracks, demos.visible, labels, errors, "auto", seed=0)
    assert np.mean(demos.labels[result.indices] == TARGET_BODY) >= 0.9
    assert result.indices.size >= 100
    picked = {p.name: p for p in result.picked}
    assert picked["is_gripper"].quantity.endswith("(salient points)")
    assert {"second_pass_saliency", "dist"} <= set(picked)
    assert result.thresholds.dist == picked["dist"].value


def test_auto_segmentation_thresholds_split_the_modes():
    from scipy.ndimage import gaussian_filter1d

    from robotap.algorithms.auto_thresholds import auto_gripper_open, auto_max_force

    rng = np.random.default_rng(4)
    openings = np.r_[rng.normal(0.08, 0.003, 400), rng.normal(0.015, 0.003, 200)]
    picked = auto_gripper_open(openings)
    assert picked.name == "gripper_open" and 0.03 < picked.value < 0.065
    assert picked.samples == 600 and picked.q10 < picked.value < picked.q90
    force = rng.normal(0, 0.5, 900)
    force[300:600] += 12.0
    smooth = gaussian_filter1d(np.abs(force), 47)
    max_force = auto_max_force(smooth).value
    assert 2.0 < max_force < 11.0  # above free-motion noise, below the contact plateau


def test_consistent_bank_drops_what_the_first_pass_contradicts():
    # Clustering that put the gripper (still in the image) and a third of the table (ends
    # elsewhere in every demo) into the target's cluster, as motion clustering does when
    # they share its motion for much of the demos.
    demos = make_servo_demos(4, 600, 60, 1)
    labels, errors = _cluster_output(demos.labels, 1)
    table = np.flatnonzero(demos.labels == 2)
    merged = (demos.labels == 0) | np.isin(np.arange(labels.size), table[: table.size // 3])
    labels[merged] = TARGET_BODY
    base = msgspec.structs.replace(PRESETS["lego_stack"], second_pass_saliency=0.0,
                                   dist=1e9, max_points=600)
    plain = select_active_points(demos.tracks, demos.visible, labels, errors, base)
    kept = select_active_points(demos.tracks, demos.visible, labels, errors, base,
                                consistent_bank=True)
    assert np.mean(demos.labels[plain.indices] == TARGET_BODY) < 0.8
    assert np.mean(demos.labels[kept.indices] == TARGET_BODY) >= 0.95
    assert not np.isin(kept.indices, np.flatnonzero(demos.labels == 0)).any()
    # It only removes: every target point the plain bank had is still there.
    target = plain.indices[demos.labels[plain.indices] == TARGET_BODY]
    assert np.isin(target, kept.indices).mean() >= 0.95
    assert kept.counts["consistent_bank"] < kept.counts["multi_cluster"]


def test_otsu_effectiveness_tells_two_kinds_from_one_bulk():
    rng = np.random.default_rng(0)
    normal = rng.normal(0, 1, 4000)
    uniform = rng.uniform(0, 1, 4000)
    two = np.r_[rng.normal(0.24, 0.05, 60), rng.normal(0.86, 0.05, 90)]
    assert otsu_effectiveness(normal, otsu_threshold(normal)) == pytest.approx(2 / np.pi, abs=0.03)
    assert otsu_effectiveness(uniform, otsu_threshold(uniform)) == pytest.approx(0.75, abs=0.02)
    assert otsu_effectiveness(two, otsu_threshold(two)) > BIMODAL_EFFECTIVENESS
    assert otsu_effectiveness(two, 2.0) == 0.0  # one side empty
    # The second pass splits two kinds of points and only trims the stragglers of one.
    split = auto_second_pass_saliency(two)
    assert 0.4 < split.value < 0.7 and split.method.startswith("otsu")
    bulk = np.clip(rng.normal(0.85, 0.04, 150), 0, 1)
    trimmed = auto_second_pass_saliency(bulk)
    assert trimmed.method.startswith("median") and trimmed.value < np.percentile(bulk, 1)


def test_a_bank_of_candidates_leaves_out_the_background_the_target_was_clustered_with():
    # The whole table put into the target's cluster (a static target and the static table
    # share one motion): the clusters' bank is mostly table, the candidates are the target.
    demos = make_servo_demos(4, 600, 60, 2)
    labels, errors = _cluster_output(demos.labels, 2)
    labels[demos.labels == 2] = TARGET_BODY
    base = msgspec.structs.replace(PRESETS["lego_stack"], second_pass_saliency=0.0,
                                   dist=1e9, max_points=600)
    plain = select_active_points(demos.tracks, demos.visible, labels, errors, base)
    own = select_active_points(demos.tracks, demos.visible, labels, errors, base,
                               bank_from="candidates")
    assert np.mean(demos.labels[plain.indices] == TARGET_BODY) < 0.7
    assert np.mean(demos.labels[own.indices] == TARGET_BODY) >= 0.95
    assert set(own.indices) <= set(np.flatnonzero(own.candidates))
    assert own.counts["candidates_bank"] >= 20
    with pytest.raises(ValueError, match="bank_from"):
        select_active_points(demos.tracks, demos.visible, labels, errors, base, bank_from="x")
