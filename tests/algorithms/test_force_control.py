"""Force phase: P-controller on z holding 1.5 N, and the +-0.3 N gate."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotap.algorithms.force_control import (
    ForceParams,
    apply_force_override,
    force_p_control,
    force_within_tolerance,
)


def test_too_little_force_presses_down_too_much_lifts():
    p = ForceParams(gain=0.005, max_speed=0.02)
    low = force_p_control(1.0, params=p)  # target 1.5 N by default
    assert low.error_n == pytest.approx(0.5)
    assert low.vz == pytest.approx(-0.0025)  # -z presses into the scene
    high = force_p_control(2.0, 1.5, p)
    assert high.vz == pytest.approx(+0.0025)
    assert force_p_control(1.5, 1.5, p).vz == 0.0


def test_stage_target_overrides_default_and_output_is_clipped():
    p = ForceParams(gain=0.01, max_speed=0.02)
    cmd = force_p_control(0.0, 10.0, p)
    assert cmd.vz == pytest.approx(-0.02)
    assert not cmd.within_tolerance


def test_press_direction_flips_the_sign():
    assert force_p_control(1.0, 1.5, ForceParams(press_direction=1)).vz > 0


def test_gate_is_plus_minus_0_3_newton():
    assert force_within_tolerance(1.25, 1.5)
    assert force_within_tolerance(1.75, 1.5)
    assert not force_within_tolerance(1.1, 1.5)
    assert not force_within_tolerance(1.85, 1.5)
    assert force_p_control(1.7, 1.5).within_tolerance
    assert not force_p_control(1.9, 1.5).within_tolerance


def test_non_finite_reading_holds_and_closes_the_gate():
    cmd = force_p_control(math.nan, 1.5)
    assert cmd.vz == 0.0 and not cmd.within_tolerance and "not finite" in cmd.reason
    assert not force_within_tolerance(math.inf, 1.5)


def test_override_replaces_only_z():
    v = np.array([0.1, 0.2, 0.3, 0.4])
    out = apply_force_override(v, -0.01)
    np.testing.assert_allclose(out, [0.1, 0.2, -0.01, 0.4])
    np.testing.assert_allclose(v, [0.1, 0.2, 0.3, 0.4])  # input untouched
    np.testing.assert_allclose(apply_force_override(np.ones(6), 0.0), [1, 1, 0, 1, 1, 1])
