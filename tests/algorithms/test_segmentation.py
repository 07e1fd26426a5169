"""Segmentation and alignment on generated demo signals with planted events."""

from __future__ import annotations

import numpy as np
import pytest

from robotap.algorithms.segmentation import (
    DemoSignals,
    SegmentationParams,
    SegmentCountMismatch,
    align_segment,
    constant_motion,
    force_events,
    gripper_events,
    motion_metric,
    normalised_force,
    resample,
    segment_demos,
)

RATE = 30.0


def _demo(rng: np.random.Generator, grasp: int, contact: tuple[int, int], release: int | None,
          frames: int = 600) -> DemoSignals:
    opening = np.full(frames, 0.08)
    opening[grasp:] = 0.02
    if release is not None:
        opening[release:] = 0.08
    opening += rng.normal(0, 0.002, frames)
    force = rng.normal(0, 0.5, frames)
    force[contact[0] : contact[1]] -= 12.0  # pressing down: negative z
    ee = rng.normal(0, 0.01, (frames, 3))
    fingers = np.gradient(opening) * RATE
    return DemoSignals(RATE, opening, ee, fingers, force)


def test_gripper_events_at_planted_crossings():
    opening = np.r_[np.full(50, 0.08), np.full(70, 0.01), np.full(30, 0.08)]
    events = gripper_events(opening, 0.04)
    assert [(e.frame, e.kind) for e in events] == [(50, "grasp"), (120, "release")]
    # The threshold decides: above every value, the gripper is always "closed".
    assert gripper_events(opening, 0.1) == []


def test_force_events_near_contact_edges_and_none_without_contact():
    rng = np.random.default_rng(0)
    params = SegmentationParams()
    force = rng.normal(0, 0.5, 600)
    force[250:420] += 12.0
    events = force_events(force, RATE, 8.0, params)
    assert [e.kind for e in events] == ["contact_start", "contact_end"]
    assert abs(events[0].frame - 250) <= 10 and abs(events[1].frame - 420) <= 10
    # Free motion: noise stays far below max_force, so the normalised force stays small.
    quiet = rng.normal(0, 0.5, 600)
    assert force_events(quiet, RATE, 8.0, params) == []
    assert normalised_force(quiet, RATE, 8.0, params).max() < 0.2
    # A force that never reaches half of max_force is not a contact either.
    weak = quiet.copy()
    weak[250:420] += 3.0
    assert force_events(weak, RATE, 8.0, params) == []


def test_segment_demos_agree_and_name_the_odd_demo():
    rng = np.random.default_rng(1)
    demos = {
        f"demo_{i}": _demo(rng, 120 + 5 * i, (250 + 4 * i, 420), 500 - 3 * i) for i in range(4)
    }
    segments = segment_demos(demos, gripper_open=0.04, max_force=8.0)
    kinds = [s.after for s in segments["demo_0"]]
    assert kinds == [None, "grasp", "contact_start", "contact_end", "release"]
    for name, segs in segments.items():
        i = int(name[-1])
        assert segs[1].start == 120 + 5 * i
        assert abs(segs[2].start - (250 + 4 * i)) <= 10
        assert segs[2].in_contact and not segs[3].in_contact
        assert segs[-1].end == 600
    demos["demo_odd"] = _demo(rng, 130, (260, 420), None)  # never releases
    with pytest.raises(SegmentCountMismatch) as err:
        segment_demos(demos, gripper_open=0.04, max_force=8.0)
    assert err.value.names == ["demo_odd"]
    assert "demo_odd" in str(err.value) and "4 of 5" in str(err.value)


def test_motion_metric_scales():
    ee = np.array([[0.2, 0.0, 0.0], [0.0, 0.0, 0.0]])
    fingers = np.array([0.0, 0.5])
    np.testing.assert_allclose(motion_metric(ee, fingers), [1.0, 0.5])


def test_alignment_follows_distance_not_time():
    speed = np.r_[np.full(50, 0.1), np.zeros(100), np.full(50, 0.1)]
    ee = np.c_[speed, np.zeros(200), np.zeros(200)]
    metric = motion_metric(ee, np.zeros(200))
    positions = align_segment(metric, 0, 200, 101)
    assert positions[0] == 0 and positions[-1] == 199
    assert np.all(np.diff(positions) >= 0)
    # Hardly any samples inside the pause; half of them before it, half after.
    assert np.sum((positions > 52) & (positions < 148)) <= 2
    assert abs(np.sum(positions < 100) - 50) <= 2
    # Constant motion: evenly spaced in time.
    even = align_segment(np.ones(200), 20, 120, 11)
    np.testing.assert_allclose(even, np.linspace(20, 119, 11))
    values = np.arange(200.0)[:, None] * np.array([1.0, 2.0])
    np.testing.assert_allclose(resample(values, np.array([10.5, 20.25])), [[10.5, 21], [20.25, 40.5]])


def test_constant_motion_detects_shared_lift_only():
    rng = np.random.default_rng(2)
    demos, length = 4, 50
    v = rng.normal(0, 0.01, (demos, length, 3))
    v[:, :20, 2] = 0.05 + rng.normal(0, 0.003, (demos, 20))
    positions = np.tile(np.linspace(0, 98, length), (demos, 1))
    found = constant_motion(v, positions, [RATE] * demos, v_max=0.2)
    assert found is not None
    assert found.start == 0 and 18 <= found.end <= 21
    assert found.velocity[2] == pytest.approx(0.05, abs=0.005)
    assert found.duration == pytest.approx((positions[0, found.end - 1]) / RATE)
    # One demo moving the other way: not a motion all demos share.
    v[0, :20, 2] = -0.05
    assert constant_motion(v, positions, [RATE] * demos, v_max=0.2) is None
    # Too slow compared with the demos' top speed.
    v[0, :20, 2] = 0.05
    assert constant_motion(v, positions, [RATE] * demos, v_max=5.0) is None


def test_constant_motion_is_the_lift_even_when_a_longer_descent_follows():
    # press_slide's segment after the grasp: up for 15 samples, then down to the board for 25.
    # The primitive is the lift that opens the segment, not the descent that outweighs it.
    rng = np.random.default_rng(3)
    demos, length = 6, 40
    v = rng.normal(0, 0.002, (demos, length, 3))
    v[:, 1:15, 2] = -0.13 + rng.normal(0, 0.01, (demos, 14))
    v[:, 17:38, 2] = 0.09 + rng.normal(0, 0.01, (demos, 21))
    positions = np.tile(np.linspace(0, 78, length), (demos, 1))
    found = constant_motion(v, positions, [RATE] * demos, v_max=0.15)
    assert found is not None
    assert found.start == 1 and found.end == 15
    assert found.velocity[2] == pytest.approx(-0.13, abs=0.01)
