"""The servo law (eq. velocity_controller): signs and magnitudes on synthetic motions, the
statistical bias of the appendix, and a closed loop through a pinhole camera."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from robotap.algorithms.jacobian import focal_length_px, normalize_points
from robotap.algorithms.limits import ControlLimits, clamp_velocity
from robotap.algorithms.point_cloud_camera import move_camera, project_points
from robotap.algorithms.point_selection import PointSelectionParams
from robotap.algorithms.servo import (
    ServoGains,
    ServoLaw,
    ServoParams,
    bidirectional_servo_step,
    gate_approach,
    servo_step,
    servo_velocity,
    solve_servo_lstsq,
)

SIZE = (480, 640)
F_TRUE = 400.0  # the simulated camera's focal length (the controller assumes 240 px)
UNIT = ServoParams(gains=ServoGains(translation=1.0, rotation=1.0))
EXACT = ServoLaw(ridge=0.0)  # closed forms below hold without the ridge's (tiny) shrink


def _cloud(rng: np.random.Generator, n: int = 128, centre=(0.0, 0.0), depth=(0.7, 1.3)):
    """[n, 3] points in the camera frame at random depths, spread over the image."""
    z = rng.uniform(*depth, n)
    xy = (rng.uniform(-0.3, 0.3, (n, 2)) + np.asarray(centre)) * z[:, None]
    return np.c_[xy, z]


def _views(action, rng, dt=1.0):
    """Current view and the view after the camera moved with `action` (the goal). Depths vary
    by +-10 %: parallax then perturbs the other axes by a few percent at most."""
    pts = _cloud(rng, depth=(0.9, 1.1))
    p, pv = project_points(pts, F_TRUE, SIZE)
    g, gv = project_points(move_camera(pts, np.asarray(action, float), dt), F_TRUE, SIZE)
    return p, pv.astype(np.float32), g, gv.astype(np.float32)


# --- signs from a pinhole camera -----------------------------------------------------------

@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_in_plane_translation_gives_only_vx_vy_of_the_right_sign(sign):
    rng = np.random.default_rng(1)
    p, pv, g, gv = _views([0.05 * sign, -0.03 * sign, 0.0, 0.0], rng)
    v = servo_velocity(p, pv, g, gv, SIZE, UNIT).velocity
    assert np.sign(v[0]) == sign and np.sign(v[1]) == -sign
    # Depth parallax makes z and rz non-zero, but far below the translation.
    assert max(abs(v[2]), abs(v[3])) < 0.05 * np.hypot(v[0], v[1])


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_rotation_about_optical_axis_gives_rz_of_the_right_sign(sign):
    rng = np.random.default_rng(2)
    p, pv, g, gv = _views([0.0, 0.0, 0.0, 0.2 * sign], rng)
    v = servo_velocity(p, pv, g, gv, SIZE, UNIT).velocity
    assert np.sign(v[3]) == sign
    # A camera roll is an exact image rotation: rz = sin(theta) (up to the ridge's 1e-5 shrink).
    assert v[3] == pytest.approx(math.sin(0.2) * sign, rel=1e-4)
    assert abs(v[2]) < 1e-9  # no zoom (bidirectional: the chord's zoom cancels)
    # vx, vy: the (small) shift of the sampled cloud's centroid about the image centre.
    assert np.hypot(v[0], v[1]) < 0.1 * abs(v[3])


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_scaling_gives_vz_of_the_right_sign(sign):
    """Moving away (+z in the action frame) shrinks the cloud: the goal seen from further away
    asks for +vz, the goal seen from closer for -vz."""
    rng = np.random.default_rng(3)
    p, pv, g, gv = _views([0.0, 0.0, 0.2 * sign, 0.0], rng)
    v = servo_velocity(p, pv, g, gv, SIZE, UNIT).velocity
    assert np.sign(v[2]) == sign
    assert abs(v[2]) > 10 * max(abs(v[0]), abs(v[1]), abs(v[3]))


# --- exact magnitudes on 2-D transforms of normalised points ------------------------------

def _centred(rng, n=64):
    uv = rng.uniform(-0.5, 0.5, (n, 2))
    return uv - uv.mean(axis=0)


def test_translation_magnitude_is_the_mean_error():
    rng = np.random.default_rng(4)
    p = rng.uniform(-0.2, 0.8, (40, 2))  # off-centre on purpose
    for law in (ServoLaw(), ServoLaw(bidirectional=False)):  # the ridge spares translation
        v = servo_step(p, p + [0.1, -0.05], law)
        np.testing.assert_allclose(v, [0.1, -0.05, 0.0, 0.0], atol=1e-12)


def test_pure_rotation_gives_sin_theta_and_no_zoom_only_when_bidirectional():
    p = _centred(np.random.default_rng(5))
    th = 0.5
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    g = p @ rot.T
    v = bidirectional_servo_step(p, g, EXACT)
    np.testing.assert_allclose(v, [0, 0, 0, math.sin(th)], atol=1e-12)
    single = servo_step(p, g, ServoLaw(bidirectional=False, ridge=0.0))
    # The forward solve alone reads the chord of the rotation as a zoom: vz = 1 - cos(theta).
    assert single[2] == pytest.approx(1 - math.cos(th), rel=1e-6)


def test_scale_magnitude_matches_closed_form():
    p = _centred(np.random.default_rng(6))
    s = 2.0  # goal twice as large: move closer
    v = bidirectional_servo_step(p, s * p, EXACT)
    assert v[2] == pytest.approx((1 / s - s) / 2, rel=1e-9)  # ((1 - s) - (1 - 1/s)) / 2
    assert v[2] == pytest.approx(bidirectional_servo_step(p, s * p)[2], rel=1e-4)  # with ridge
    single = servo_step(p, s * p, ServoLaw(bidirectional=False, ridge=0.0))
    assert single[2] == pytest.approx(1 - s, rel=1e-9)


def test_gains_scale_each_axis():
    p = _centred(np.random.default_rng(7))
    g = 1.1 * p + [0.02, 0.01]
    params = ServoParams(gains=ServoGains(translation=2.0, z=3.0, rotation=5.0), law=EXACT,
                         selection=PointSelectionParams(top_fraction=1.0))
    pts = p * 240 + [320, 240]
    gp = g * 240 + [320, 240]
    ones = np.ones(len(p))
    res = servo_velocity(pts, ones, gp, ones, SIZE, params)
    np.testing.assert_allclose(res.velocity, res.raw * [2, 2, 3, 5])
    np.testing.assert_allclose(res.raw, bidirectional_servo_step(
        normalize_points(pts, SIZE), normalize_points(gp, SIZE), EXACT), atol=1e-12)


def test_six_dof_tilt_sign_from_pinhole():
    rng = np.random.default_rng(8)
    params = ServoParams(law=ServoLaw(dof=6), gains=ServoGains(translation=1.0, rotation=1.0))
    for axis in (3, 4):
        action = np.zeros(6)
        action[axis] = 0.05
        p, pv, g, gv = _views(action, rng)
        v = servo_velocity(p, pv, g, gv, SIZE, params).velocity
        assert v.shape == (6,)
        assert v[axis] > 0, (axis, v)


def test_ridge_keeps_a_collapsed_cloud_from_exploding():
    p = np.full((20, 2), 0.3) + np.random.default_rng(0).normal(0, 1e-9, (20, 2))
    v = servo_step(p, p + 0.01)
    assert np.isfinite(v).all() and abs(v[2]) < 1.0 and abs(v[3]) < 1.0
    np.testing.assert_allclose(v[:2], 0.01, rtol=1e-9)
    # Without the ridge the same solve is (numerically) singular in z and rz.
    jac = np.zeros((3, 2, 4))
    jac[:, 0, 0] = jac[:, 1, 1] = 1.0
    np.testing.assert_allclose(solve_servo_lstsq(jac, np.ones((3, 2))), [1, 1, 0, 0], atol=1e-12)


# --- statistical bias (appendix "Statistical Bias and the Jacobian") -------------------------

def test_noise_biases_single_direction_towards_zoom_out_and_bidirectional_cancels_it():
    """At the goal with zero-mean pixel noise of std sigma on p and g, the forward solve alone
    gives E[vz] = sigma_p^2 / (||p||^2 + sigma_p^2) (the appendix's formula; on centred
    coordinates sigma_p^2 = 2 (N - 1) sigma^2), a zoom-out; the bidirectional update ~0."""
    rng = np.random.default_rng(0)
    n, sigma, draws = 64, 0.03, 3000
    g = rng.uniform(-0.3, 0.3, (n, 2))
    gc = g - g.mean(axis=0)
    s2 = 2 * (n - 1) * sigma**2
    predicted = s2 / ((gc**2).sum() + s2)
    single, both = [], []
    law1 = ServoLaw(bidirectional=False)
    for _ in range(draws):
        p_n = g + rng.normal(0, sigma, g.shape)
        g_n = g + rng.normal(0, sigma, g.shape)
        single.append(servo_step(p_n, g_n, law1)[2])
        both.append(servo_step(p_n, g_n)[2])
    single, both = np.array(single), np.array(both)
    se = single.std() / math.sqrt(draws)
    assert predicted > 0.02  # the set-up makes the bias measurable
    assert single.mean() == pytest.approx(predicted, rel=0.1)
    assert abs(single.mean() - predicted) < 5 * se + 0.02 * predicted
    assert abs(both.mean()) < 0.1 * predicted
    assert abs(both.mean()) < 5 * both.std() / math.sqrt(draws) + 1e-3


# --- closed loop through a pinhole camera ----------------------------------------------------

def _start_from_goal(goal_pts, scale, angle, offset):
    """The camera backed off so the cloud looks `scale` x smaller, rotated by `angle` about the
    optical axis and shifted sideways."""
    pts = goal_pts.copy()
    pts[:, 2] += goal_pts[:, 2].mean() * (scale - 1)
    pts[:, :2] += np.asarray(offset)
    c, s = math.cos(angle), math.sin(angle)
    return pts @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T


def run_closed_loop(law: ServoLaw, seed: int, *, steps=250, noise_px=0.5, scale=4.0,
                    angle=math.pi / 2, centre=(0.0, 0.0), dt=0.1):
    """Servo a random-depth cloud from the start view to the goal view; returns (final true
    median pixel error, max camera-frame point position error in units of the goal depth)."""
    rng = np.random.default_rng(seed)
    goal3 = _cloud(rng, centre=centre)
    g, gv = project_points(goal3, F_TRUE, SIZE)
    cur3 = _start_from_goal(goal3, scale, angle, (0.2, -0.15))
    params = ServoParams(law=law, gains=ServoGains(translation=1.0, rotation=1.0))
    limits = ControlLimits(max_linear_speed=0.5, max_angular_speed=1.0, max_linear_accel=2.0,
                           max_angular_accel=4.0)
    prev = None
    for _ in range(steps):
        p, pv = project_points(cur3, F_TRUE, SIZE)
        res = servo_velocity(p + rng.normal(0, noise_px, p.shape), pv.astype(float),
                             g + rng.normal(0, noise_px, g.shape), gv.astype(float), SIZE, params)
        v, _ = clamp_velocity(res.velocity, prev, dt, limits)
        prev = v
        cur3 = move_camera(cur3, v, dt)
    p, pv = project_points(cur3, F_TRUE, SIZE)
    err = float(np.nanmedian(np.linalg.norm(p - g, axis=1)))
    return err, float(np.abs(cur3 - goal3).max())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_full_controller_converges_from_4x_scale_and_90_degrees(seed):
    err, pose = run_closed_loop(ServoLaw(), seed)
    assert err < 0.5, err  # pixels, with 0.5 px tracker noise
    assert pose < 2e-3, pose


def test_report_ablated_variants_in_closed_loop(capsys):
    """Report, not assert (the paper's ablation is issue 8's): how each variant ends up from
    4x / 90 degrees, with 2 px of noise, centred and off-centre object."""
    variants = {
        "full": ServoLaw(),
        "single_direction": ServoLaw(bidirectional=False),
        "no_ortho": ServoLaw(orthogonalize=False),
        "six_dof": ServoLaw(dof=6),
    }
    lines = []
    for name, law in variants.items():
        for centre in ((0.0, 0.0), (0.25, 0.2)):
            res = [run_closed_loop(law, s, noise_px=2.0, centre=centre, steps=200) for s in range(3)]
            errs = ", ".join(f"{e:.2f}" for e, _ in res)
            ok = sum(e < 1.0 for e, _ in res)
            lines.append(f"{name:17s} centre={centre}  final px error [{errs}]  converged {ok}/3")
    with capsys.disabled():
        print("\nclosed-loop ablation (report only):\n  " + "\n  ".join(lines))


# --- robustness --------------------------------------------------------------------------------

def test_too_few_points_gives_zero_and_a_reason():
    rng = np.random.default_rng(9)
    p = rng.uniform(0, 400, (20, 2))
    vis = np.zeros(20)
    vis[:7] = 1.0
    res = servo_velocity(p, vis, p + 5, np.ones(20), SIZE, ServoParams())
    np.testing.assert_array_equal(res.velocity, 0.0)
    assert "only 7 of 20" in res.reason
    assert not res.selection.mask.any()


_finite_or_not = st.one_of(
    st.floats(-1e4, 1e4, allow_nan=False),
    st.sampled_from([math.nan, math.inf, -math.inf]),
)


@settings(max_examples=150, deadline=None)
@given(
    pts=hnp.arrays(np.float64, (24, 2), elements=_finite_or_not),
    goal=hnp.arrays(np.float64, (24, 2), elements=_finite_or_not),
    vis=hnp.arrays(np.float64, 24, elements=st.one_of(st.floats(0, 1), st.just(math.nan))),
    law=st.sampled_from([ServoLaw(), ServoLaw(bidirectional=False), ServoLaw(orthogonalize=False),
                         ServoLaw(dof=6)]),
)
def test_never_a_non_finite_command(pts, goal, vis, law):
    params = ServoParams(law=law, selection=PointSelectionParams(min_points=4))
    res = servo_velocity(pts, vis, goal, np.ones(24), SIZE, params)
    assert res.velocity.shape == (law.dof,)
    assert np.isfinite(res.velocity).all()
    if not res.reason:
        assert res.selection.count >= 4
    else:
        np.testing.assert_array_equal(res.velocity, 0.0)


def test_focal_length_used_by_default_is_half_height():
    assert focal_length_px(SIZE, ServoParams().camera) == pytest.approx(240.0)


def test_nan_and_inf_tracks_give_zero_and_a_reason_not_nan():
    n = 32
    pts = np.full((n, 2), np.nan)
    pts[:5] = np.inf
    res = servo_velocity(pts, np.ones(n), np.zeros((n, 2)), np.ones(n), SIZE, ServoParams())
    np.testing.assert_array_equal(res.velocity, 0.0)
    assert "only 0 of 32 points" in res.reason
    res = servo_velocity(np.zeros((n, 2)), np.full(n, np.nan), np.zeros((n, 2)), np.ones(n), SIZE)
    np.testing.assert_array_equal(res.velocity, 0.0)
    assert res.reason



# --- the approach gate (an extension) ------------------------------------------------------

def test_gate_approach_scales_only_an_approaching_z():
    v = np.array([0.01, -0.02, -0.05, 0.1])
    np.testing.assert_allclose(gate_approach(v, 5.0, 20.0), [0.01, -0.02, -0.0375, 0.1])
    np.testing.assert_allclose(gate_approach(v, 40.0, 20.0), [0.01, -0.02, 0.0, 0.1])
    np.testing.assert_allclose(gate_approach(v, 40.0, 0.0), v)  # 0: off
    retreat = np.array([0.01, -0.02, 0.05, 0.1])
    np.testing.assert_allclose(gate_approach(retreat, 40.0, 20.0), retreat)


def test_approach_gate_holds_the_descent_until_the_points_are_on_their_goals():
    """Goal seen from closer and shifted sideways: without the gate the law approaches at
    once; with it, not while the shift is over the gate, and fully once it is gone."""
    rng = np.random.default_rng(7)
    pts = _cloud(rng, depth=(0.9, 1.1))
    p, pv = project_points(pts, F_TRUE, SIZE)
    closer = move_camera(pts, np.array([0.0, 0.0, -0.2, 0.0]), 1.0)
    g_on, gv_on = project_points(closer, F_TRUE, SIZE)
    g_off, gv_off = g_on + [30.0, 0.0], gv_on  # 30 px to the side of the closer view
    gated = ServoParams(gains=UNIT.gains, approach_gate_px=20.0)
    free = servo_velocity(p, pv, g_off, gv_off, SIZE, UNIT).velocity
    held = servo_velocity(p, pv, g_off, gv_off, SIZE, gated).velocity
    assert free[2] < 0 and held[2] == 0.0
    np.testing.assert_allclose(held[[0, 1, 3]], free[[0, 1, 3]])  # only z is held back
    on = servo_velocity(p, pv, g_on, gv_on, SIZE, gated)
    lateral_px = np.hypot(*on.raw[:2]) * focal_length_px(SIZE, UNIT.camera)
    assert lateral_px < 2.0  # parallax only
    np.testing.assert_allclose(on.velocity[2], on.raw[2] * (1 - lateral_px / 20.0))
