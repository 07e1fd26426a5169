"""Velocity limits: speed, rate (acceleration), deadband, non-finite rejection."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from robotap.algorithms.limits import ControlLimits, axis_limits, clamp_velocity

LIMITS = ControlLimits(max_linear_speed=0.1, max_angular_speed=0.5, max_linear_accel=0.5,
                       max_angular_accel=2.0)


def test_speed_limit_per_axis_group_is_reported():
    out, rep = clamp_velocity(np.array([0.3, -0.05, -0.2, 1.0]), None, 1.0,
                              ControlLimits(max_linear_accel=None, max_angular_accel=None))
    np.testing.assert_allclose(out, [0.1, -0.05, -0.1, 0.5])
    np.testing.assert_array_equal(rep.speed_limited, [True, False, True, True])
    assert rep.changed and rep.reason == ""


def test_rate_limit_moves_at_most_accel_times_dt():
    prev = np.array([0.0, 0.05, 0.0, 0.0])
    out, rep = clamp_velocity(np.array([0.1, -0.1, 0.01, 0.5]), prev, 0.1, LIMITS)
    # linear: 0.5 m/s^2 * 0.1 s = 0.05; angular: 2 rad/s^2 * 0.1 s = 0.2
    np.testing.assert_allclose(out, [0.05, 0.0, 0.01, 0.2])
    np.testing.assert_array_equal(rep.accel_limited, [True, True, False, True])


def test_rate_limiter_caps_dt():
    out, _ = clamp_velocity(np.array([0.1, 0, 0, 0]), np.zeros(4), 10.0, LIMITS)
    assert out[0] == pytest.approx(0.5 * LIMITS.max_dt_s)


def test_deadband_zeroes_small_components():
    limits = ControlLimits(linear_deadband=0.002, angular_deadband=0.01, max_linear_accel=None,
                           max_angular_accel=None)
    out, rep = clamp_velocity(np.array([0.001, 0.003, -0.0019, 0.009]), None, 0.1, limits)
    np.testing.assert_allclose(out, [0.0, 0.003, 0.0, 0.0])
    np.testing.assert_array_equal(rep.deadbanded, [True, False, True, True])


def test_per_axis_speed_limits_override_groups():
    limits = ControlLimits(max_speed_per_axis=(0.1, 0.2, 0.05, 0.3), max_linear_accel=None,
                           max_angular_accel=None)
    out, _ = clamp_velocity(np.full(4, 1.0), None, 0.1, limits)
    np.testing.assert_allclose(out, [0.1, 0.2, 0.05, 0.3])
    with pytest.raises(ValueError, match="max_speed_per_axis has 4 entries"):
        axis_limits(limits, 6)


def test_non_finite_request_gives_zero_and_reason():
    out, rep = clamp_velocity(np.array([0.01, math.nan, 0.0, math.inf]), np.full(4, 0.05), 0.1,
                              LIMITS)
    np.testing.assert_array_equal(out, 0.0)
    assert "axes [1, 3]" in rep.reason


_any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=300, deadline=None)
@given(
    v=hnp.arrays(np.float64, st.sampled_from([4, 6]), elements=_any_float),
    prev_scale=st.floats(0.0, 1.0),
    dt=st.one_of(st.floats(-1.0, 5.0), st.just(math.nan)),
    lin=st.floats(1e-3, 2.0),
    ang=st.floats(1e-3, 5.0),
    acc=st.one_of(st.none(), st.floats(1e-3, 10.0)),
)
def test_output_never_exceeds_limits_and_is_never_nan(v, prev_scale, dt, lin, ang, acc):
    limits = ControlLimits(max_linear_speed=lin, max_angular_speed=ang, max_linear_accel=acc,
                           max_angular_accel=acc)
    dof = v.shape[0]
    speed, accel, _ = axis_limits(limits, dof)
    prev = prev_scale * speed * np.where(np.arange(dof) % 2 == 0, 1.0, -1.0)
    out, rep = clamp_velocity(v, prev, dt, limits)
    assert out.shape == (dof,)
    assert np.isfinite(out).all()
    assert (np.abs(out) <= speed * (1 + 1e-12)).all()
    if rep.reason:
        np.testing.assert_array_equal(out, 0.0)
    else:
        used_dt = min(max(dt if math.isfinite(dt) else 0.0, 0.0), limits.max_dt_s)
        limited = np.isfinite(accel)
        step = accel[limited] * used_dt
        assert (np.abs(out - prev)[limited] <= step + 1e-12).all()


def test_preserve_direction_scales_the_whole_command_into_the_limits():
    limits = ControlLimits(preserve_direction=True, max_linear_accel=None, max_angular_accel=None)
    v = np.array([0.3, -0.05, 0.02, 0.4])
    out = clamp_velocity(v, v, 0.1, limits).velocity
    np.testing.assert_allclose(out, v / 3.0)  # x at its 0.1 m/s; the rest in proportion
    assert np.all(np.abs(out[:3]) <= 0.1) and abs(out[3]) <= 0.5
    clipped = clamp_velocity(v, v, 0.1, ControlLimits(max_linear_accel=None,
                                                      max_angular_accel=None)).velocity
    np.testing.assert_allclose(clipped, [0.1, -0.05, 0.02, 0.4])  # the default: axis by axis
    # Within the limits nothing changes.
    small = np.array([0.05, 0.01, 0.0, 0.1])
    np.testing.assert_allclose(clamp_velocity(small, small, 0.1, limits).velocity, small)
