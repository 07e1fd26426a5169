"""The rigid bank filter: points that move with the first-pass points across demos, on a
generated static target standing at a different place on the table in every demo."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from robotap.algorithms.active_points import select_active_points
from robotap.algorithms.plan_thresholds import PRESETS
from robotap.algorithms.rigid_bank import (
    MIN_ANCHORS,
    cross_demo_spread,
    end_view_positions,
    rigid_with_anchors,
)

D, L = 5, 30


def _similarity(k: complex, t: np.ndarray, p: np.ndarray) -> np.ndarray:
    z = (p @ np.array([1.0, 1j])) * k
    return np.stack([z.real, z.imag], axis=-1) + t


def _scene(seed: int, noise_px: float = 0.3):
    """A target (40 points, object frame) placed at a random pose on a table (120 points,
    world frame) in each of D demos; the camera funnels from a far, shifted, turned view to
    the same end view of the target in every demo (the end view maps the object frame to
    the image). Returns tracks [D, N, L, 2], visible [D, N, L] and the target mask [N]:
    points 0-9 are the close-up points (visible in the last third only), 10-39 the rest of
    the target (visible from the start to 80 % of the segment), the table from the start to
    70 %."""
    rng = np.random.default_rng(seed)
    target = rng.uniform(-30, 30, (40, 2))
    table = rng.uniform(-150, 150, (120, 2))
    end_k, end_t = 4.0 + 0j, np.array([320.0, 240.0])
    tracks = np.zeros((D, 160, L, 2))
    for d in range(D):
        # The target's pose on the table (world = yaw * object + shift); table points in the
        # object frame of this demo are therefore elsewhere in every demo.
        yaw, shift = rng.uniform(-0.8, 0.8), rng.uniform(-60, 60, 2)
        to_world = np.exp(1j * yaw)
        table_obj = _similarity(1 / to_world, np.zeros(2), table - shift)
        start_k = 1.0 * np.exp(1j * rng.uniform(-0.5, 0.5))
        start_t = np.array([320.0, 240.0]) + rng.uniform(-80, 80, 2)
        for s in range(L):
            f = s / (L - 1)
            k = start_k * (1 - f) + end_k * f
            t = start_t * (1 - f) + end_t * f
            tracks[d, :40, s] = _similarity(k, t, target)
            tracks[d, 40:, s] = _similarity(k, t, table_obj)
    tracks += rng.normal(0, noise_px, tracks.shape)
    visible = np.zeros((D, 160, L), bool)
    visible[:, :10, 2 * L // 3:] = True
    visible[:, 10:40, : int(0.8 * L)] = True
    visible[:, 40:, : int(0.7 * L)] = True
    on_target = np.arange(160) < 40
    return tracks, visible, on_target


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_target_is_rigid_with_its_close_up_points_and_the_table_is_not(seed):
    tracks, visible, on_target = _scene(seed)
    # The anchors are the close-up points only, seen with the rest of the target and the
    # table in a few samples around two thirds of the segment.
    rigid = rigid_with_anchors(tracks, visible, np.arange(10), 5.0)
    assert rigid is not None
    assert rigid[:40].all(), np.flatnonzero(~rigid[:40])
    assert not rigid[40:].any(), np.flatnonzero(rigid[40:]) + 40


def test_a_point_seen_in_one_demo_is_not_judged_rigid():
    tracks, visible, _ = _scene(0)
    visible[1:, 20] = False  # target point 20: demo 0 only
    rigid = rigid_with_anchors(tracks, visible, np.arange(10), 5.0)
    assert not rigid[20] and rigid[21]
    spread = cross_demo_spread(end_view_positions(tracks, visible, np.arange(10),
                                                  tracks[0, :10, -1]))
    assert np.isinf(spread[20]) and np.isfinite(spread[21])


def test_too_few_anchors_measure_nothing():
    tracks, visible, _ = _scene(0)
    assert rigid_with_anchors(tracks, visible, np.arange(MIN_ANCHORS - 1), 5.0) is None
    # Anchors unseen at the end do not count.
    visible[:, 3:10, -1] = False
    assert rigid_with_anchors(tracks, visible, np.arange(10), 5.0) is None


def test_a_view_the_anchors_cannot_map_is_skipped():
    tracks, visible, _ = _scene(0)
    # In demo 2 the anchors are mistracked everywhere: no view of it maps, so its points
    # say nothing, and the other demos still judge them.
    tracks[2, :10] += np.random.default_rng(5).uniform(-200, 200, (10, L, 2))
    positions = end_view_positions(tracks, visible, np.arange(10), tracks[0, :10, -1])
    assert np.isnan(positions[2]).all()
    assert np.isfinite(positions[0, :10, -1]).all()


def test_the_selection_bank_drops_the_table_sharing_the_targets_cluster():
    tracks, visible, on_target = _scene(0)
    # One motion cluster for the target and the table (both still in every demo).
    labels = np.zeros(160, np.int64)
    errors = np.full(160, 1e-4)
    # The paper's row, with the filters this scene does not exercise opened up.
    thresholds = msgspec.structs.replace(PRESETS["lego_stack"], is_gripper=0.05,
                                         second_pass_saliency=0.2, dist=1000.0)
    plain = select_active_points(tracks, visible, labels, errors, thresholds)
    rigid = select_active_points(tracks, visible, labels, errors, thresholds, rigid_bank_px=5.0)
    assert plain.counts["multi_cluster"] == 160
    assert on_target[plain.indices].mean() < 0.5
    assert rigid.counts["rigid_bank"] == 40
    assert on_target[rigid.indices].all() and rigid.indices.size >= 30
