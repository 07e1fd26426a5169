"""The stage machine on small exact plans (thresholds, x1.01 growth, force gate, gripper,
constant motion, timeouts, no-command cases) and one closed loop over a simulated camera."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from robotap.algorithms.force_control import ForceParams
from robotap.algorithms.point_cloud_camera import move_camera, project_points
from robotap.algorithms.stage_machine import (
    GripperParams,
    Observation,
    StageMachine,
    StageMachineParams,
)
from robotap.arrays import pack
from robotap.motion_plan import (
    ConstantMotionStage,
    ForceStage,
    GripperStage,
    MotionPlan,
    ServoStage,
    make_servo_segment,
)
from robotap.tracking.protocol import QueryFeatures

IMAGE = (240, 320)  # (H, W)


def _features(n: int) -> QueryFeatures:
    return QueryFeatures(backend="oracle", fingerprint="test-fp", count=n,
                         arrays={"ids": pack(np.arange(n, dtype=np.int32))})


def _segment(tracks: np.ndarray, vis: np.ndarray | None = None):
    tracks = np.asarray(tracks, dtype=np.float32)
    if vis is None:
        vis = np.ones(tracks.shape[:3], dtype=np.float32)
    return make_servo_segment(_features(tracks.shape[2]), tracks, vis, IMAGE)


def _plan(*stages) -> MotionPlan:
    return MotionPlan(task_name="test", tracker_backend="oracle", tracker_fingerprint="test-fp",
                      stages=list(stages))


def _grid(n: int = 10) -> np.ndarray:
    """[n, 2] px, spread over the image (so zoom and rotation are observable); values exact in
    float32 (quarter pixels), so thresholds compare exactly after the plan's float32 storage."""
    rng = np.random.default_rng(3)
    grid = np.column_stack([rng.uniform(60, 260, n), rng.uniform(40, 200, n)])
    return np.round(grid * 4.0) / 4.0


def _obs(t: float, points, stage: int = 0, **kw) -> Observation:
    points = np.asarray(points, dtype=np.float64)
    vis = kw.pop("visibility", np.ones(points.shape[0]))
    return Observation(time_s=t, points=points, visibility=vis, tracks_time_s=t,
                       tracks_stage=stage, **kw)


def _follow_plan():
    """D=2 demos, T=4 frames, N=10 points. Demo 1 sits 100 px right of demo 0 at the start and
    4 px right at the end, seen there with visibility 0.5 (demo 0: 1.0)."""
    base = _grid()
    frames = np.stack([base + [10.0 * k, 0.0] for k in range(4)])  # [T, N, 2]
    demo1 = frames + np.array([100.0, 0.0])
    demo1[-1] = frames[-1] + [4.0, 0.0]
    tracks = np.stack([frames, demo1])
    vis = np.ones((2, 4, 10), dtype=np.float32)
    vis[1, -1] = 0.5
    return tracks, _plan(ServoStage(name="approach", segment=_segment(tracks, vis)))


def test_follow_advances_below_12px_and_final_threshold_grows_1_01_per_step():
    tracks, plan = _follow_plan()
    sm = StageMachine(plan)
    s = sm.initial_state()
    # Start 5 px from demo 0's first frame (95+ px from demo 1's): demo 0 is chosen, 5 < 12
    # so frame 0 -> 1.
    s, out = sm.step(s, _obs(0.0, tracks[0, 0] + [3.0, 4.0]))
    assert (s.demo_index, s.phase, s.frame_index) == (0, "follow", 1)
    assert out.status.error_px == pytest.approx(5.0)
    assert out.status.threshold_px == 12.0
    assert out.status.points_used == 8  # max(ceil(0.3 * 10), min_points = 8)
    assert out.velocity is not None and out.servo_target is not None
    assert out.servo_target.used.sum() == 8
    # Exactly 12 px is not below 12 px: stay on frame 1.
    s, out = sm.step(s, _obs(0.1, tracks[0, 1] + [12.0, 0.0]))
    assert s.frame_index == 1 and out.status.error_px == pytest.approx(12.0)
    s, _ = sm.step(s, _obs(0.2, tracks[0, 1] + [11.9, 0.0]))
    assert s.frame_index == 2
    # Reaching frame T-1 starts the final phase.
    s, _ = sm.step(s, _obs(0.3, tracks[0, 2]))
    assert (s.phase, s.frame_index, s.final_steps) == ("final", 3, 0)

    # Final target: visibility-weighted mean of the last frames, demo 0 (w 1) and demo 1 (+4 px,
    # w 0.5): +4 * 0.5 / 1.5 = +4/3 px.
    goal = tracks[0, -1] + [4.0 / 3.0, 0.0]
    # A constant 2.5 px error: 2 * 1.01^22 = 2.4899 < 2.5 < 2 * 1.01^23 = 2.5147, so the stage
    # ends on the 24th final step (j = 23), not before.
    t = 0.4
    for j in range(23):
        s, out = sm.step(s, _obs(t, goal + [2.5, 0.0]))
        t += 0.1
        assert out.servo_target is not None
        np.testing.assert_allclose(out.servo_target.goal_points, goal, atol=1e-4)
        assert out.status.threshold_px == pytest.approx(2.0 * 1.01**j)
        assert s.stage_index == 0 and s.final_steps == j + 1, j
    s, out = sm.step(s, _obs(t, goal + [2.5, 0.0]))
    assert out.status.threshold_px == pytest.approx(2.0 * 1.01**23)
    assert s.stage_index == 1 and s.outcome == "succeeded" and out.outcome == "succeeded"


def test_nearest_demo_is_chosen_by_first_frame_distance():
    tracks, plan = _follow_plan()
    sm = StageMachine(plan)
    s, _ = sm.step(sm.initial_state(), _obs(0.0, tracks[1, 0] + [30.0, 0.0]))
    assert s.demo_index == 1
    s, _ = sm.step(sm.initial_state(), _obs(0.0, tracks[1, 0] - [60.0, 0.0]))
    assert s.demo_index == 0  # 40 px from demo 0, 60 px from demo 1


def test_servo_command_direction_in_camera_frame():
    """Points left of their goal: the goal is the image shifted right, i.e. the camera must move
    left (camera twist vx < 0); the output twist is the camera's, after the rate limiter."""
    tracks, plan = _follow_plan()
    sm = StageMachine(plan)
    s, out = sm.step(sm.initial_state(), _obs(0.0, tracks[0, 0] - [8.0, 0.0]))
    vx, vy, vz, wz = out.velocity
    assert vx < 0 and abs(vy) < 1e-3 * abs(vx) and abs(vz) < 1e-3 * abs(vx)
    # Default gains 0.5, f = 120 px at 90 degrees: 0.5 * 8 / 120 = 0.0333 m/s (below limits).
    assert vx == pytest.approx(-0.5 * 8.0 / 120.0, rel=1e-5)
    assert out.velocity_frame == "camera" and not out.clamp.speed_limited.any()


def _force_plan(target_n: float = 1.5):
    base = _grid()
    tracks = np.stack([np.stack([base, base + [5.0, 0.0]])])  # D=1, T=2
    return tracks, _plan(ForceStage(name="press", segment=_segment(tracks),
                                    target_force_n=target_n))


def test_force_stage_replaces_z_and_gates_progress_on_force_band():
    tracks, plan = _force_plan()
    params = StageMachineParams(force=ForceParams(gain=0.005))
    sm = StageMachine(plan, params)
    # Zoom error (points spread 2 % wider than the goal, < 12 px): the servo alone would ask
    # for z; the force law replaces it. 1.0 N is 0.5 N under target: outside +-0.3 N, no
    # advance; camera moves towards the scene (+z camera) at 0.005 * 0.5.
    centre = np.array([160.0, 120.0])
    zoomed = centre + (tracks[0, 0] - centre) * 1.02
    s, out = sm.step(sm.initial_state(), _obs(0.0, zoomed, force_z_n=1.0))
    assert s.frame_index == 0 and out.status.error_px < 12
    assert out.force is not None and not out.force.within_tolerance
    assert out.velocity[2] == pytest.approx(0.005 * 0.5)
    # The same step without the force override would have a non-zero z from the zoom.
    servo_only = StageMachine(_plan(ServoStage(name="s", segment=_segment(tracks))), params)
    _, plain = servo_only.step(servo_only.initial_state(), _obs(0.0, zoomed))
    assert abs(plain.velocity[2]) > 1e-3
    # 1.3 N is within 0.3 N: advance to frame 1 = T-1 -> final.
    s, out = sm.step(s, _obs(0.1, zoomed, force_z_n=1.3))
    assert s.phase == "final" and out.force.within_tolerance
    # Final error 0 but 1.9 N (0.4 N over): not done; retract (camera -z).
    goal = tracks[0, 1]
    s, out = sm.step(s, _obs(0.2, goal, force_z_n=1.9))
    assert s.stage_index == 0 and out.velocity[2] == pytest.approx(-0.005 * 0.4)
    s, out = sm.step(s, _obs(0.3, goal, force_z_n=1.6))
    assert s.outcome == "succeeded"
    # A missing force reading in a force stage: no command, with the reason.
    s, out = sm.step(sm.initial_state(), _obs(0.0, zoomed))
    assert out.velocity is None and "force" in out.no_command_reason


def test_no_command_cases_never_give_a_velocity():
    tracks, plan = _follow_plan()
    sm = StageMachine(plan)
    s0 = sm.initial_state()
    good = tracks[0, 0]
    cases = {
        "no tracks": Observation(time_s=0.0),
        "stage": _obs(0.0, good, stage=3),
        "stale": Observation(time_s=2.0, points=good, visibility=np.ones(10), tracks_time_s=1.0,
                             tracks_stage=0),
        "shape": _obs(0.0, good[:9]),
        "only 7": _obs(0.0, good, visibility=np.r_[np.ones(7), np.zeros(3)]),
        "points": _obs(0.0, np.full((10, 2), np.nan)),
        "inf": _obs(0.0, np.where(np.arange(10)[:, None] < 4, np.inf, good)),
    }
    for name, obs in cases.items():
        s, out = sm.step(s0, obs)
        assert out.velocity is None, name
        assert out.no_command_reason, name
        assert s.stage_index == 0 and s.frame_index == 0 and s.outcome == "running", name
    s, out = sm.step(s0, Observation(time_s=math.nan))
    assert out.velocity is None and "time" in out.no_command_reason and s == s0


def test_step_is_pure():
    tracks, plan = _follow_plan()
    sm = StageMachine(plan)
    s0 = sm.initial_state()
    obs = _obs(0.0, tracks[0, 0] + [1.0, 2.0])
    before = msgspec.to_builtins(s0)
    a = sm.step(s0, obs)
    b = sm.step(s0, obs)
    assert msgspec.to_builtins(s0) == before
    assert a[0] == b[0] and a[1].velocity == b[1].velocity


def test_servo_stage_times_out_with_reason():
    tracks, plan = _follow_plan()
    sm = StageMachine(_plan(ServoStage(name="approach", segment=_segment(tracks), timeout_s=1.0)))
    s = sm.initial_state()
    far = tracks[0, 0] + [50.0, 0.0]  # 50 px: never advances
    for k in range(11):
        s, out = sm.step(s, _obs(0.1 * k, far))
    assert s.outcome == "running"
    s, out = sm.step(s, _obs(1.2, far))
    assert s.outcome == "failed" and out.outcome == "failed" and out.velocity is None
    assert "approach" in s.reason and "timed out" in s.reason and "frame 0" in s.reason
    # Once failed, it stays failed and commands nothing.
    s2, out2 = sm.step(s, _obs(1.3, tracks[0, 0]))
    assert s2.outcome == "failed" and out2.velocity is None


def test_gripper_stage_waits_for_width_or_stop_and_times_out():
    plan = _plan(GripperStage(name="grasp", action="close", target_width_m=0.0, timeout_s=3.0),
                 GripperStage(name="release", action="open", target_width_m=0.08))
    sm = StageMachine(plan, StageMachineParams(gripper=GripperParams(
        width_tolerance_m=0.004, min_actuation_s=0.5, still_s=0.3)))
    s = sm.initial_state()
    # Closing on an object: stops at 3 cm. Not moving before 0.5 s (not started) is not done.
    s, out = sm.step(s, Observation(time_s=0.0, gripper_width_m=0.08, gripper_moving=False))
    assert out.gripper.action == "close" and out.gripper.width_m == 0.0
    assert out.velocity == (0.0, 0.0, 0.0, 0.0)
    s, _ = sm.step(s, Observation(time_s=0.4, gripper_width_m=0.08, gripper_moving=False))
    assert s.stage_index == 0
    s, _ = sm.step(s, Observation(time_s=0.6, gripper_width_m=0.05, gripper_moving=True))
    s, _ = sm.step(s, Observation(time_s=0.8, gripper_width_m=0.03, gripper_moving=False))
    s, _ = sm.step(s, Observation(time_s=1.0, gripper_width_m=0.03, gripper_moving=False))
    assert s.stage_index == 0  # still for 0.2 s < 0.3 s
    s, out = sm.step(s, Observation(time_s=1.15, gripper_width_m=0.03, gripper_moving=False))
    assert s.stage_index == 1 and out.query_stage is None
    # Opening: done as soon as the width is within 4 mm of 8 cm.
    s, out = sm.step(s, Observation(time_s=2.0, gripper_width_m=0.07, gripper_moving=True))
    assert s.stage_index == 1 and out.gripper.action == "open"
    s, out = sm.step(s, Observation(time_s=2.1, gripper_width_m=0.077, gripper_moving=True))
    assert s.outcome == "succeeded"
    # A gripper that never gets there fails the run after its timeout.
    s = sm.initial_state()
    for t in (0.0, 1.0, 2.0, 3.0):
        s, out = sm.step(s, Observation(time_s=t, gripper_width_m=0.08, gripper_moving=True))
    assert s.outcome == "running"
    s, out = sm.step(s, Observation(time_s=3.1, gripper_width_m=0.08, gripper_moving=True))
    assert s.outcome == "failed" and "grasp" in s.reason


def test_constant_motion_is_rate_limited_and_ends_after_duration():
    tracks, _ = _follow_plan()
    plan = _plan(ConstantMotionStage(name="lift", velocity=(0.0, 0.0, 0.08, 0.0), duration_s=1.0,
                                     frame="base"),
                 ServoStage(name="next", segment=_segment(tracks)))
    sm = StageMachine(plan)  # default accel limit 0.5 m/s^2, max dt 0.2 s
    s = sm.initial_state()
    s, out = sm.step(s, Observation(time_s=0.0))
    # First step: dt = max_dt 0.2 s, so at most 0.1 m/s: 0.08 passes.
    assert out.velocity == pytest.approx((0.0, 0.0, 0.08, 0.0)) and out.velocity_frame == "base"
    assert out.query_stage == 1  # the tracker can load the next stage's points already
    plan_fast = _plan(ConstantMotionStage(name="lift", velocity=(0.3, 0.0, 0.0, 0.0),
                                          duration_s=1.0))
    fast = StageMachine(plan_fast)
    s, out = fast.step(fast.initial_state(), Observation(time_s=0.0))
    assert out.velocity[0] == pytest.approx(0.1)  # speed limit 0.1 m/s
    assert out.clamp.speed_limited[0]
    s = sm.initial_state()
    for k in range(10):
        s, out = sm.step(s, Observation(time_s=0.1 * k))
        assert s.stage_index == 0
    s, out = sm.step(s, Observation(time_s=1.0))
    assert s.stage_index == 1 and s.outcome == "running"


def test_plan_and_params_must_agree_on_dof():
    tracks, plan = _follow_plan()
    from robotap.algorithms.servo import ServoLaw, ServoParams

    with pytest.raises(ValueError, match="DoF"):
        StageMachine(plan, StageMachineParams(servo=ServoParams(law=ServoLaw(dof=6))))


# ------------------------------------------------------------------------------ closed loop


def _rot_z(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_closed_loop_plan_servo_grasp_lift_succeeds():
    """A pinhole camera (60 degree vertical FOV, unlike the controller's assumed 90) over a
    random-depth cloud; two demos approach the goal view from different starts; the robot
    starts from a third view (rotated 0.8 rad, 0.15 m further, shifted) and runs servo ->
    close gripper -> lift on the stage machine's own commands."""
    rng = np.random.default_rng(7)
    m = 48
    goal_cloud = np.column_stack([rng.uniform(-0.12, 0.12, m), rng.uniform(-0.09, 0.09, m),
                                  0.4 + rng.uniform(-0.05, 0.05, m)])  # goal camera frame, m
    focal = (IMAGE[0] / 2) / math.tan(math.radians(30.0))

    def view(theta: float, shift: np.ndarray) -> np.ndarray:
        return goal_cloud @ _rot_z(theta).T + shift

    t_frames = 12
    demos = []
    for theta0, shift0 in ((0.3, np.array([0.03, -0.02, 0.08])),
                           (-0.2, np.array([-0.04, 0.01, 0.05]))):
        frames = []
        for a in np.linspace(1.0, 0.0, t_frames):
            px, _ = project_points(view(a * theta0, a * shift0), focal, IMAGE)
            frames.append(px)
        demos.append(np.stack(frames))
    tracks = np.stack(demos)  # [2, T, m, 2]
    segment = _segment(tracks)
    plan = _plan(
        ServoStage(name="approach", segment=segment, timeout_s=60.0),
        GripperStage(name="grasp", action="close", target_width_m=0.0),
        ConstantMotionStage(name="lift", velocity=(0.0, 0.0, -0.05, 0.0), duration_s=0.5),
    )
    sm = StageMachine(plan)
    cloud = view(0.8, np.array([0.04, 0.03, 0.15]))
    goal_px, _ = project_points(goal_cloud, focal, IMAGE)
    start_err = np.median(np.linalg.norm(project_points(cloud, focal, IMAGE)[0] - goal_px, axis=1))
    s = sm.initial_state()
    width, dt, t = 0.08, 0.1, 0.0
    servo_steps, cloud_at_servo_end = 0, None
    for _ in range(1200):
        px, visible = project_points(cloud, focal, IMAGE)
        obs = Observation(time_s=t, points=px, visibility=visible.astype(np.float64),
                          tracks_time_s=t, tracks_stage=0, gripper_width_m=width,
                          gripper_moving=width > 0.03)
        s, out = sm.step(s, obs)
        if s.stage_index == 0:
            servo_steps += 1
        if out.gripper is not None and out.gripper.action == "close":
            width = max(0.03, width - 0.01)  # closes on an object 3 cm wide
        if out.velocity is not None:
            assert out.velocity_frame == "camera"
            twist = np.asarray(out.velocity)
            # The camera integrates the commanded twist (move_camera takes the action frame).
            cloud = move_camera(cloud, -twist, dt)
        if cloud_at_servo_end is None and s.stage_index > 0:
            cloud_at_servo_end = cloud
        t += dt
        if s.outcome != "running":
            break
    assert s.outcome == "succeeded", s.reason
    # When the servo stage ended, the true view was within a few pixels of the goal view
    # (both demos end there, so the averaged final target is the goal). The stage ends on the
    # 30th percentile of the used points' error against a threshold grown from 2 px, so the
    # median over all points is a little higher.
    end_px, _ = project_points(cloud_at_servo_end, focal, IMAGE)
    err = np.linalg.norm(end_px - goal_px, axis=1)
    print(f"closed loop: servo stage took {servo_steps} steps, median error {start_err:.1f} px "
          f"-> {np.median(err):.2f} px (max {err.max():.2f} px)")
    assert start_err > 30.0
    assert np.median(err) < 5.0 and err.max() < 10.0
    # The lift moved the camera back along its optical axis: the cloud is further away.
    assert cloud[:, 2].mean() > cloud_at_servo_end[:, 2].mean() + 0.01


# ------------------------------------------------------------------------------ properties

_PLAN_TRACKS, _PLAN = _follow_plan()
_FORCE_TRACKS, _FORCE_PLAN = _force_plan()
_MACHINES = (StageMachine(_PLAN), StageMachine(_FORCE_PLAN))
_floats = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=150, deadline=None)
@given(
    which=st.integers(0, 1),
    offsets=hnp.arrays(np.float64, (10, 2), elements=st.one_of(
        st.floats(-400, 400), st.sampled_from([np.nan, np.inf, -np.inf]))),
    vis=hnp.arrays(np.float64, (10,), elements=st.one_of(
        st.floats(0, 1), st.sampled_from([np.nan, -1.0, 2.0]))),
    force=_floats,
    steps=st.integers(1, 4),
)
def test_outputs_are_finite_and_within_limits(which, offsets, vis, force, steps):
    sm = _MACHINES[which]
    tracks = (_PLAN_TRACKS, _FORCE_TRACKS)[which]
    limits = sm.params.limits
    speed = np.r_[[limits.max_linear_speed] * 3, [limits.max_angular_speed]]
    s = sm.initial_state()
    for k in range(steps):
        obs = _obs(0.1 * k, tracks[0, 0] + offsets * (k + 1) / steps, visibility=vis,
                   force_z_n=force)
        s, out = sm.step(s, obs)
        if out.velocity is None:
            assert out.no_command_reason
            continue
        v = np.asarray(out.velocity)
        assert np.isfinite(v).all()
        assert (np.abs(v) <= speed + 1e-12).all()


def test_a_stage_whose_points_are_never_in_view_fails_after_select_s():
    from robotap.algorithms.stage_machine import StageTimeouts

    _, plan = _follow_plan()
    machine = StageMachine(plan, StageMachineParams(timeouts=StageTimeouts(select_s=2.0)))
    state = machine.initial_state()
    hidden = np.zeros(10)
    for k in range(25):
        obs = Observation(time_s=0.1 * k, points=_grid(), visibility=hidden,
                          tracks_time_s=0.1 * k, tracks_stage=0)
        state, out = machine.step(state, obs)
        if out.outcome != "running":
            break
    assert out.outcome == "failed" and "hidden or out of view" in out.reason
    assert 2.0 < 0.1 * k <= 2.3  # failed at the first step after 2 s, long before servo_s


def test_a_failed_stage_is_retried_from_the_servo_stage_before_it():
    from robotap.algorithms.stage_machine import RetryParams, StageTimeouts

    tracks, _ = _follow_plan()
    first = ServoStage(name="reach", segment=_segment(tracks))
    second = ServoStage(name="place", segment=_segment(tracks))
    plan = _plan(first, second)
    params = StageMachineParams(timeouts=StageTimeouts(select_s=1.0),
                                retry=RetryParams(max_retries=1))
    machine = StageMachine(plan, params)
    state = machine.initial_state()
    start = tracks[0, 0]
    t, stages_seen = 0.0, []
    # Stage 0 sees its points (at its demo's start: it converges); stage 1's never come into
    # view, so it fails, goes back to stage 0 once, and then fails the run.
    for _ in range(2000):
        t += 0.1
        visible = state.stage_index == 0
        obs = _obs(t, start if visible else _grid(), stage=state.stage_index,
                   visibility=np.ones(10) if visible else np.zeros(10))
        state, out = machine.step(state, obs)
        if state.phase != "done":
            stages_seen.append(state.stage_index)
        if out.outcome != "running":
            break
        if visible and state.stage_index == 0 and out.velocity is not None:
            start = start + 0.5 * (tracks[0, min(state.frame_index, 3)] - start)
    assert out.outcome == "failed"
    assert state.retries == 1
    assert "after 1 retries" in out.reason and "retry 1 of 1 from stage 0" in out.reason
    # 0 ... 1 ... back to 0 ... 1: the retry re-ran stage 0.
    changes = [s for k, s in enumerate(stages_seen) if k == 0 or s != stages_seen[k - 1]]
    assert changes == [0, 1, 0, 1]


def test_without_retries_a_failed_stage_fails_the_run_as_in_the_paper():
    from robotap.algorithms.stage_machine import StageTimeouts

    tracks, _ = _follow_plan()
    plan = _plan(ServoStage(name="reach", segment=_segment(tracks)),
                 ServoStage(name="place", segment=_segment(tracks)))
    machine = StageMachine(plan, StageMachineParams(timeouts=StageTimeouts(select_s=1.0)))
    state = msgspec.structs.replace(machine.initial_state(), stage_index=1)
    for k in range(30):
        state, out = machine.step(state, _obs(0.1 * k, _grid(), stage=1, visibility=np.zeros(10)))
        if out.outcome != "running":
            break
    assert out.outcome == "failed" and state.retries == 0 and "retries" not in out.reason


def test_search_turns_the_camera_one_way_then_the_other_while_no_demo_can_be_chosen():
    from robotap.algorithms.look_around import SearchParams, search_yaw_rate
    from robotap.algorithms.stage_machine import StageTimeouts

    sp = SearchParams(yaw_rate=0.5, after_s=1.0, sweep_rad=1.0)  # a 2 s sweep
    rates = [search_yaw_rate(t, sp) for t in (0.5, 1.5, 2.9, 3.1, 6.9, 7.1, 10.9, 11.1)]
    assert rates == [0.0, 0.5, 0.5, -0.5, -0.5, 0.5, 0.5, -0.5]
    assert search_yaw_rate(5.0, SearchParams()) == 0.0  # off by default
    _, plan = _follow_plan()
    machine = StageMachine(plan, StageMachineParams(timeouts=StageTimeouts(select_s=30.0),
                                                    search=sp))
    state = machine.initial_state()
    yaws = []
    for k in range(40):
        obs = _obs(0.1 * k, _grid(), visibility=np.zeros(10))
        state, out = machine.step(state, obs)
        yaws.append(None if out.velocity is None else out.velocity)
    assert all(v is None for v in yaws[:10])  # waits after_s first
    one_way = [v for v in yaws[11:30] if v is not None]
    other_way = [v for v in yaws[32:] if v is not None]
    assert one_way and all(v[:3] == (0.0, 0.0, 0.0) and v[3] > 0 for v in one_way)
    assert other_way and all(v[3] < 0 for v in other_way)  # rate-limited, not instantly
    # Once the points are in view the stage proceeds as usual.
    tracks, _ = _follow_plan()
    state, out = machine.step(state, _obs(4.1, tracks[0, 0]))
    assert state.phase == "follow" and out.servo_target is not None


def test_points_lost_while_following_stop_then_look_around_then_fail_after_select_s():
    from robotap.algorithms.look_around import SearchParams
    from robotap.algorithms.stage_machine import StageTimeouts

    tracks, plan = _follow_plan()
    sp = SearchParams(yaw_rate=0.5, after_s=1.0, sweep_rad=1.0, rise_speed=0.02, rise_s=1.0)
    machine = StageMachine(plan, StageMachineParams(timeouts=StageTimeouts(select_s=4.0),
                                                    search=sp))
    state, out = machine.step(machine.initial_state(), _obs(0.0, tracks[0, 0]))
    assert state.phase == "follow" and out.velocity is not None
    frame = state.frame_index
    hidden = np.zeros(10)
    outs = []
    for k in range(1, 60):  # the points went behind the gripper at t = 0.1
        state, out = machine.step(state, _obs(0.1 * k, tracks[0, 0], visibility=hidden))
        outs.append(out)
        if out.outcome != "running":
            break
    # At once: no command (zero velocity), and no servo target; the frame followed is kept.
    assert outs[0].velocity is None and state.frame_index == frame
    looks = [o.velocity for o in outs[11:30] if o.velocity is not None]
    assert looks and all(v[3] > 0 for v in looks) and all(o.servo_target is None for o in outs[11:30])
    assert any(v[2] < 0 for v in looks)  # backs away along the optical axis for rise_s
    assert all(o.velocity is None or o.velocity[2] == 0 for o in outs[25:39])
    assert out.outcome == "failed" and "lost its points for 4" in out.reason
    assert 4.0 < 0.1 * k <= 4.4


def test_a_glimpse_of_the_points_does_not_restart_the_look_around():
    from robotap.algorithms.look_around import SearchParams
    from robotap.algorithms.stage_machine import StageTimeouts

    tracks, plan = _follow_plan()
    sp = SearchParams(yaw_rate=0.5, after_s=1.0, sweep_rad=1.0)
    machine = StageMachine(plan, StageMachineParams(timeouts=StageTimeouts(select_s=30.0),
                                                    search=sp))
    state, _ = machine.step(machine.initial_state(), _obs(0.0, tracks[0, 0]))
    for k in range(1, 20):
        state, _ = machine.step(state, _obs(0.1 * k, tracks[0, 0], visibility=np.zeros(10)))
    lost_at = state.lost_since_s
    assert lost_at == pytest.approx(0.1)
    state, out = machine.step(state, _obs(2.0, tracks[0, 0]))  # one frame in view: servo
    assert out.servo_target is not None and state.lost_since_s == lost_at
    state, out = machine.step(state, _obs(2.1, tracks[0, 0], visibility=np.zeros(10)))
    assert out.velocity is not None and out.velocity[3] > 0  # the search goes on, no wait
    for k in range(22, 35):  # in view for longer than after_s: the search is over
        state, out = machine.step(state, _obs(0.1 * k, tracks[0, 0]))
    assert state.lost_since_s is None and state.found_since_s is None


# --- re-acquisition after a stall (an extension) --------------------------------------------

def test_a_stalled_follow_asks_the_tracker_to_find_its_points_again_and_progress_does_not():
    from robotap.algorithms.stage_machine import ReacquireParams

    tracks, plan = _follow_plan()
    params = StageMachineParams(reacquire=ReacquireParams(after_s=1.0, min_improvement=0.1))
    sm = StageMachine(plan, params)
    s = sm.initial_state()
    s, out = sm.step(s, _obs(0.0, tracks[0, 0] + [3.0, 4.0]))  # frame 0 -> 1 (5 px)
    assert s.frame_index == 1 and out.query_generation == 0
    # Stuck 20 px off frame 1 (the threshold is 12 px): no progress for 1 s -> generation 1.
    gens = []
    for k in range(25):
        s, out = sm.step(s, _obs((k + 1) / 10, tracks[0, 1] + [20.0, 0.0]))
        gens.append(out.query_generation)
    assert s.frame_index == 1
    # The first stuck step sets the best (t 0.1); 1 s later (t 1.1) generation 1; watching
    # starts afresh on the next step (t 1.2) and asks again at t 2.2: once per stalled second.
    assert gens == [0] * 10 + [1] * 11 + [2] * 4
    assert s.reacquisitions == 2
    t = 2.6
    # Shrinking by more than 10 % a step is progress: no request however long it lasts.
    err = 20.0
    for _ in range(15):
        err *= 0.85
        s, out = sm.step(s, _obs(t, tracks[0, 1] + [max(err, 12.5), 0.0]))
        t += 0.1
        if err < 12.5:
            break
    assert out.query_generation == 2
    # Off by default (the paper): the same stall asks for nothing.
    plain = StageMachine(plan)
    s = plain.initial_state()
    s, _ = plain.step(s, _obs(0.0, tracks[0, 0] + [3.0, 4.0]))
    for k in range(30):
        s, out = plain.step(s, _obs(0.1 + 0.1 * k, tracks[0, 1] + [20.0, 0.0]))
        assert out.query_generation == 0


def test_the_final_phase_never_asks_for_re_acquisition():
    from robotap.algorithms.stage_machine import ReacquireParams

    tracks, plan = _follow_plan()
    sm = StageMachine(plan, StageMachineParams(reacquire=ReacquireParams(after_s=0.5)))
    s = sm.initial_state()
    s, _ = sm.step(s, _obs(0.0, tracks[0, 0]))
    s, _ = sm.step(s, _obs(0.1, tracks[0, 1]))
    s, _ = sm.step(s, _obs(0.2, tracks[0, 2]))
    assert s.phase == "final"
    goal = tracks[0, -1] + [4.0 / 3.0, 0.0]
    for k in range(15):  # 2.4 px off, under the growing threshold only after a while
        s, out = sm.step(s, _obs(0.3 + 0.1 * k, goal + [1.9 + 0.5, 0.0]))
        assert out.query_generation == 0


# --- the final phase's settle (an extension) -------------------------------------------------

def _in_final(sm):
    tracks, _ = _follow_plan()
    s = sm.initial_state()
    for k in range(3):  # frames 0, 1, 2 met: the final phase
        s, _ = sm.step(s, _obs(0.1 * k, tracks[0, k]))
    assert s.phase == "final"
    return s, tracks[0, -1] + [4.0 / 3.0, 0.0]  # the visibility-weighted final goal


def test_a_final_phase_at_rest_above_its_threshold_ends_after_final_settle_s():
    from robotap.algorithms.targets import TargetParams

    _, plan = _follow_plan()
    sm = StageMachine(plan, StageMachineParams(targets=TargetParams(final_settle_s=1.0)))
    s, goal = _in_final(sm)
    # Closing in by 15 % a step is getting closer: no settle, though the error stays far above
    # the paper's threshold (2 px x 1.01 a step) all along.
    err, t = 60.0, 0.3
    for _ in range(15):
        s, out = sm.step(s, _obs(t, goal + [err, 0.0]))
        assert s.phase == "final" and out.outcome == "running"
        err, t = err * 0.85, t + 0.1
    # Then at rest 5.2 px off: the first step at rest is the best, 1 s later the stage ends.
    rest = t
    while s.phase == "final":
        s, out = sm.step(s, _obs(t, goal + [err, 0.0]))
        t += 0.1
        assert t - rest < 1.25
    assert out.outcome == "succeeded" and math.isclose(t - 0.1 - rest, 1.0, abs_tol=1e-9)


def test_without_final_settle_the_same_rest_waits_for_the_threshold():
    _, plan = _follow_plan()
    sm = StageMachine(plan)  # the paper: the threshold alone ends the final phase
    s, goal = _in_final(sm)
    steps = 0
    while s.phase == "final":
        s, out = sm.step(s, _obs(0.3 + 0.1 * steps, goal + [5.2, 0.0]))
        steps += 1
    # 2 * 1.01**n > 5.2 first at n = 97: 9.7 s of rest instead of 1 s.
    assert out.outcome == "succeeded" and steps == 1 + math.ceil(math.log(5.2 / 2) / math.log(1.01))


# --- final-phase queries (an extension) -------------------------------------------------------

def test_the_final_phase_asks_for_the_segments_final_queries_where_it_has_them():
    tracks, plain = _follow_plan()
    seg = plain.stages[0].segment
    with_final = _plan(ServoStage(name="approach", segment=msgspec.structs.replace(
        seg, final_features=_features(seg.shape[2]))))
    for plan, in_final in ((plain, "stage"), (with_final, "final")):
        sm = StageMachine(plan)
        s = sm.initial_state()
        sets = []
        for k in range(3):  # frames 0, 1, 2 met: the last step enters the final phase
            s, out = sm.step(s, _obs(0.1 * k, tracks[0, k]))
            sets.append((s.phase, out.query_set))
        assert sets == [("follow", "stage"), ("follow", "stage"), ("final", in_final)]
        goal = tracks[0, -1] + [4.0 / 3.0, 0.0]
        s, out = sm.step(s, _obs(0.3, goal + [30.0, 0.0]))
        assert (s.phase, out.query_set, out.query_stage) == ("final", in_final, 0)
        s, out = sm.step(s, _obs(0.4, goal))  # on the goal: the stage, and the plan, end
        assert out.outcome == "succeeded" and out.query_set == "stage"


def test_a_final_phase_that_cannot_find_its_end_view_set_goes_back_to_the_stage_set():
    tracks, plain = _follow_plan()
    seg = plain.stages[0].segment
    plan = _plan(ServoStage(name="approach", segment=msgspec.structs.replace(
        seg, final_features=_features(seg.shape[2]))))
    n = seg.shape[2]
    for fallback_s, want in ((3.0, "stage"), (0.0, "final")):
        params = StageMachineParams()
        params = msgspec.structs.replace(params, reacquire=msgspec.structs.replace(
            params.reacquire, final_fallback_s=fallback_s))
        sm = StageMachine(plan, params)
        s = sm.initial_state()
        for k in range(3):
            s, out = sm.step(s, _obs(0.1 * k, tracks[0, k]))
        assert (s.phase, out.query_set) == ("final", "final")
        # The end-view set finds nothing: no command at once, and after 3 s the stage's set.
        t, sets = 0.3, []
        while t < 4.0:
            s, out = sm.step(s, _obs(t, tracks[0, -1], visibility=np.zeros(n)))
            assert out.velocity is None and out.outcome == "running"
            sets.append((round(t, 1), out.query_set))
            t += 0.1
        assert sets[0] == (0.3, "final")
        assert dict(sets)[3.2] == "final" and dict(sets)[3.3] == want  # 3.0 s after 0.3 s
        # Found again 30 px off (still the final phase): it stays on that set.
        s, out = sm.step(s, _obs(t, tracks[0, -1] + [30.0, 0.0]))
        assert out.velocity is not None and (s.phase, out.query_set) == ("final", want)
        assert s.final_fallback is (want == "stage")
    # The next stage starts afresh (the flag is per stage).
    assert sm._enter_stage(s, 0).final_fallback is False
