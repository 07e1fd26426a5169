"""The stage machine: runs a motion plan one control step at a time (paper, "Approach", step 4:
"execute this motion plan using the low-level controller in a sequential fashion, advancing
stages based on a simple final-error criterion").

`StageMachine(plan, params).step(state, observation) -> (state, outputs)` is pure: the state is
a small immutable Struct the caller keeps (the sequencer actor), the observation is what the
sensors said at this step, the outputs are what to command. Nothing here sleeps or reads a clock.

Per stage kind:
- servo: select the nearest demo, follow its frames (advance when the 30th-percentile error is
  under 12 px), then converge on the demos' visibility-weighted final frame (2 px, x1.01 per
  step); `targets.py`, `servo.py`.
- force: the same, with the vertical velocity from the force P-controller and progress gated on
  the force being within tolerance (`force_control.py`).
- gripper: command the width, hold still, done when the width is reached or the gripper has
  stopped (closing on an object stops short of the target).
- constant_motion: open-loop velocity for a duration.
Every stage has a timeout; exceeding it ends the run with outcome `failed` and a reason.

Velocity outputs are twists in `frame` (`camera`: the camera's own twist in its frame, x right,
y down, z along the optical axis, m/s and rad/s, 4-DoF [vx, vy, vz, wz] or 6-DoF [vx, vy, vz,
wx, wy, wz]; `base`: the arm's base frame, constant-motion stages only), always after
`limits.clamp_velocity`. The servo law's own action frame (`jacobian.py`: the negated camera
twist at unit depth) is converted by `camera_twist_from_action`. `velocity is None` means "no command": the arm should stop
(too few usable points, stale tracks, missing force reading, run over).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import msgspec
import numpy as np

from robotap.algorithms.force_control import (
    ForceParams,
    apply_force_override,
    force_p_control,
)
from robotap.algorithms.jacobian import camera_twist_from_action
from robotap.algorithms.limits import ClampReport, ControlLimits, clamp_velocity
from robotap.algorithms.look_around import SearchParams, search_command
from robotap.algorithms.ride_watch import RideWatchParams
from robotap.algorithms.servo import ServoParams, servo_velocity
from robotap.algorithms.targets import (
    ServoProgress,
    TargetParams,
    advance_progress,
    choose_nearest_demo,
    final_phase_target,
    percentile_error_px,
    progress_error_percentile,
    progress_threshold_px,
    registered_final_target,
    start_progress,
)
from robotap.motion_plan import (
    ConstantMotionStage,
    ForceStage,
    GripperStage,
    MotionPlan,
    ServoStage,
    StageKind,
    stage_kind,
    validate_plan,
)

__all__ = [
    "GripperParams",
    "StageTimeouts",
    "StageMachineParams",
    "RetryParams",
    "ReacquireParams",
    "Observation",
    "MachineState",
    "ServoTargetOut",
    "GripperCommandOut",
    "ForceOut",
    "StageStatusOut",
    "StepOutputs",
    "StageMachine",
    "stage_kind",
    "camera_twist_from_action",
]

_Seconds = Annotated[float, msgspec.Meta(gt=0.0, le=86400.0)]
_NonNegSeconds = Annotated[float, msgspec.Meta(ge=0.0, le=86400.0)]

Outcome = Literal["running", "succeeded", "failed"]
VelocityFrame = Literal["camera", "base"]


class GripperParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """width_tolerance_m: the stage is done when |width - target| is within this.
    min_actuation_s: before this long after the command, a gripper that reports "not moving"
        has probably not started yet, so stillness does not end the stage.
    still_s: after `min_actuation_s`, the stage is also done when the gripper has reported "not
        moving" for this long (it closed on an object, or stopped at its limit).
    """

    width_tolerance_m: Annotated[float, msgspec.Meta(gt=0.0)] = 0.004
    min_actuation_s: _NonNegSeconds = 0.5
    still_s: _NonNegSeconds = 0.3


class StageTimeouts(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Default timeouts per stage kind (a stage's own `timeout_s` overrides them).
    constant_motion_margin_s: a constant-motion stage times out at duration + this."""

    servo_s: _Seconds = 120.0
    force_s: _Seconds = 120.0
    # A servo/force stage that cannot pick a demo this long (its points are not in view:
    # the gripper hides them, or they are out of the image) fails now, not at its timeout.
    select_s: _Seconds = 10.0
    gripper_s: _Seconds = 10.0
    constant_motion_margin_s: _Seconds = 2.0


class RetryParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """An extension (the paper: "no re-planning"; a failed stage ends the run).

    max_retries: this many times per run, a servo or force stage that fails (its points never
        come into view, or it times out) sends the run back to the servo stage before it
        instead of failing; if that stage's points are not in view either, it fails in turn
        and the run goes back further, while retries last. 0 (default): the paper's behaviour.
    """

    max_retries: Annotated[int, msgspec.Meta(ge=0, le=20)] = 0


class ReacquireParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """An extension (off in the paper, whose TAPIR matches every query against the whole frame
    at each step).

    after_s: a servo/force stage whose point error has not fallen by `min_improvement` (a
        fraction of its best) for this long on the same demo frame (follow phase) asks the
        tracker to find its points again from the plan's query features (the
        `query_generation` of the outputs goes up); 0 (default): never.
    min_improvement: what counts as progress, relative to the best error since the last
        progress.
    final_fallback_s: for segments with final-phase queries (`planning.final_queries`): a
        final phase on the end-view set whose points have been out of view for this long
        (timed from when the stage lost them) goes back to the stage's own query set for the
        rest of the stage (the tracker finds the points again from those); 0: never. Plans
        without final-phase queries (the paper's) are not affected.

    Why: a tracker that follows its points frame to frame (the classical tracker's Lucas-
    Kanade) can carry them onto the wrong texture, typically while the held object passes over
    the target; the servo then sees tracks that fit no motion towards their goals and stalls.
    The end-view set is found only near the demos' end view: a follow phase that passed its
    last frame with the camera still far off (the classical tracker on insert's peg) switched
    to a set it cannot find, and the stage failed 25 s later on points it had been tracking.
    """

    after_s: Annotated[float, msgspec.Meta(ge=0.0, le=600.0)] = 0.0
    min_improvement: Annotated[float, msgspec.Meta(gt=0.0, lt=1.0)] = 0.1
    final_fallback_s: Annotated[float, msgspec.Meta(ge=0.0, le=600.0)] = 3.0


class StageMachineParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Everything the stage machine needs besides the plan.

    max_track_age_s: tracks whose frame is older than this (observation time minus the frame's
        time) give no command: servoing on stale points drives past the goal.
    ride_watch: an extension (off in the paper) that the sequencer actor applies to the
        observations before this machine sees them: points that ride with the camera, far
        from their goals, are occluded for the rest of the stage (`algorithms.ride_watch`).
    """

    servo: ServoParams = ServoParams()
    limits: ControlLimits = ControlLimits()
    targets: TargetParams = TargetParams()
    reacquire: ReacquireParams = ReacquireParams()
    force: ForceParams = ForceParams()
    gripper: GripperParams = GripperParams()
    timeouts: StageTimeouts = StageTimeouts()
    max_track_age_s: _Seconds = 0.5
    retry: RetryParams = RetryParams()
    search: SearchParams = SearchParams()
    ride_watch: RideWatchParams = RideWatchParams()


class Observation(msgspec.Struct, frozen=True, kw_only=True):
    """What the sensors said at this step. Anything may be missing (None).

    time_s: now, seconds on the run's monotonic timeline.
    points: [N, 2] float pixels (x, y), the tracks of the stage named by `tracks_stage`.
    visibility: [N] float in [0, 1].
    tracks_time_s: capture time of the frame the tracks are from (same timeline as `time_s`).
    tracks_stage: the index of the stage whose query set the tracker was running (tracks of
        another stage's points are ignored: the tracker switches query sets a frame late).
    gripper_width_m: finger opening, metres. gripper_moving: whether the fingers are moving.
    force_z_n: vertical contact force, N, positive when pressing into the scene.
    """

    time_s: float
    points: np.ndarray | None = None
    visibility: np.ndarray | None = None
    tracks_time_s: float | None = None
    tracks_stage: int | None = None
    gripper_width_m: float | None = None
    gripper_moving: bool | None = None
    force_z_n: float | None = None


class MachineState(msgspec.Struct, frozen=True, kw_only=True):
    """The stage machine's whole memory (plain values: it can be logged and replayed).

    stage_index: current stage (== number of stages once the plan is done).
    stage_started_s: when the current stage began (None: not yet begun).
    phase: servo/force: "select" (choose a demo), "follow", "final"; gripper: "actuate";
        constant_motion: "move"; "done" when the run is over.
    demo_index, frame_index: the demo followed and its frame k (follow phase).
    final_steps: evaluated steps spent in the final phase (the threshold's exponent).
    frame_steps: evaluated steps spent on the current follow frame (its threshold's exponent).
    still_since_s: since when the gripper has reported not moving (gripper stages).
    last_velocity, last_frame, last_time_s: the last command sent (for the rate limiter).
    outcome, reason: running / succeeded / failed, and why.
    retries: how many failed stages were retried (`RetryParams`); last_failure: the latest
        of those failures.
    lost_since_s: since when a servo/force stage that had chosen a demo has had too few of
        its points in view to servo (None: it has them); found_since_s: since when it has had
        them again (the search ends once that lasts `SearchParams.after_s`).
    best_error_px, best_since_s: the lowest point error on the current goal (a follow frame,
        or the final phase's) and since when it has stood (`ReacquireParams`,
        `TargetParams.final_settle_s`); reacquisitions: how many times
        the tracker was asked to find its points again in this run.
    final_fallback: the current stage's final phase gave up its end-view query set
        (`ReacquireParams.final_fallback_s`).
    """

    stage_index: int = 0
    stage_started_s: float | None = None
    phase: str = "select"
    demo_index: int = -1
    frame_index: int = 0
    final_steps: int = 0
    frame_steps: int = 0
    still_since_s: float | None = None
    last_velocity: tuple[float, ...] = ()
    last_frame: VelocityFrame = "camera"
    last_time_s: float | None = None
    outcome: Outcome = "running"
    reason: str = ""
    retries: int = 0
    last_failure: str = ""
    lost_since_s: float | None = None
    found_since_s: float | None = None
    best_error_px: float = math.inf
    best_since_s: float | None = None
    reacquisitions: int = 0
    final_fallback: bool = False


class ServoTargetOut(msgspec.Struct, frozen=True, kw_only=True):
    """goal_points: [N, 2] float64 px (NaN where no demo sees the point); goal_visibility: [N];
    used: [N] bool, the points the servo used this step (all False when there was no command)."""

    stage_index: int
    phase: str
    demo_index: int
    frame_index: int
    goal_points: np.ndarray
    goal_visibility: np.ndarray
    used: np.ndarray


class GripperCommandOut(msgspec.Struct, frozen=True, kw_only=True):
    action: Literal["open", "close"]
    width_m: float


class ForceOut(msgspec.Struct, frozen=True, kw_only=True):
    """The force phase this step: vz is the P-controller's action-frame z velocity (m/s)
    that replaced the servo's; within_tolerance gates progress."""

    target_n: float
    measured_n: float
    vz: float
    within_tolerance: bool


class StageStatusOut(msgspec.Struct, frozen=True, kw_only=True):
    """For displays and logs. error_px / threshold_px are NaN where they do not apply."""

    index: int
    name: str
    kind: StageKind | Literal[""]  # "" once the plan is done
    phase: str
    demo_index: int = -1
    frame_index: int = -1
    num_frames: int = 0
    error_px: float = math.nan
    threshold_px: float = math.nan
    points_used: int = 0
    elapsed_s: float = 0.0
    timeout_s: float = math.inf


# Which of a stage's query sets the tracker runs (`StepOutputs.query_set`).
QuerySet = Literal["stage", "final"]


class StepOutputs(msgspec.Struct, frozen=True, kw_only=True):
    """velocity: the clamped twist in `velocity_frame`, or None for "no command" (stop), with
    `no_command_reason` saying why. clamp: what the limiter changed. servo_target: for servo and
    force stages. query_stage: the stage whose query features the tracker should be running now
    (the current servo/force stage, or the next one while a gripper/motion stage runs; None
    when no servo stage is left); query_generation: goes up each time the tracker should find
    that set's points again (`ReacquireParams`); query_set: which of that stage's feature
    sets, "stage" (its `features`) or, in the final phase of a segment that has them, "final"
    (its `final_features`, queried where the demos end). gripper: the gripper command of a gripper
    stage. force: set during force stages. status, outcome, reason: where the run stands."""

    velocity: tuple[float, ...] | None
    velocity_frame: VelocityFrame = "camera"
    no_command_reason: str = ""
    clamp: ClampReport | None = None
    servo_target: ServoTargetOut | None = None
    query_stage: int | None = None
    query_generation: int = 0
    query_set: QuerySet = "stage"
    gripper: GripperCommandOut | None = None
    force: ForceOut | None = None
    status: StageStatusOut
    outcome: Outcome = "running"
    reason: str = ""


class _Segment:
    """A servo segment's arrays decoded once (float64) and its final-phase target."""

    def __init__(self, stage: ServoStage | ForceStage, final_target: str = "mean") -> None:
        _, tracks, vis = stage.segment.arrays()
        self.tracks = np.asarray(tracks, dtype=np.float64)  # [D, T, N, 2]
        self.visibility = np.asarray(vis, dtype=np.float64)  # [D, T, N]
        target = registered_final_target if final_target == "registered" else final_phase_target
        self.final_points, self.final_visibility = target(self.tracks[:, -1],
                                                          self.visibility[:, -1])
        self.image_size = stage.segment.image_size
        self.num_demos, self.num_frames, self.num_points = self.visibility.shape
        self.has_final_features = stage.segment.final_features is not None


class StageMachine:
    """Runs `plan` with `params`. Holds only immutable, precomputed data; all run state is in
    the `MachineState` passed to and returned from `step`."""

    def __init__(self, plan: MotionPlan, params: StageMachineParams | None = None) -> None:
        params = StageMachineParams() if params is None else params
        validate_plan(plan)
        if plan.dof != params.servo.law.dof:
            raise ValueError(
                f"plan {plan.task_name!r} is for a {plan.dof}-DoF controller, the servo law is "
                f"configured for {params.servo.law.dof} DoF (servo.law.dof)"
            )
        self.plan = plan
        self.params = params
        self.dof = plan.dof
        self._segments: dict[int, _Segment] = {
            i: _Segment(s, self.params.targets.final_target)
            for i, s in enumerate(plan.stages) if isinstance(s, (ServoStage, ForceStage))
        }

    # ----------------------------------------------------------------------------- helpers

    def initial_state(self) -> MachineState:
        return MachineState(last_velocity=(0.0,) * self.dof)

    def timeout_s(self, index: int) -> float:
        stage = self.plan.stages[index]
        t = self.params.timeouts
        if isinstance(stage, ConstantMotionStage):
            return stage.duration_s + t.constant_motion_margin_s
        if stage.timeout_s is not None:
            return stage.timeout_s
        return {"servo": t.servo_s, "force": t.force_s, "gripper": t.gripper_s}[stage_kind(stage)]

    def query_stage(self, index: int) -> int | None:
        """The first servo/force stage at or after `index` (the tracker's query set)."""
        for j in range(index, len(self.plan.stages)):
            if j in self._segments:
                return j
        return None

    def query_set(self, state: MachineState) -> QuerySet:
        """"final" while the current stage is in its final phase and its segment has final
        features (`ServoSegment.final_features`), unless that phase has given them up
        (`MachineState.final_fallback`); else "stage"."""
        seg = self._segments.get(state.stage_index)
        return "final" if seg is not None and seg.has_final_features and (
            state.phase == "final") and not state.final_fallback else "stage"

    def _status(self, state: MachineState, now: float, **extra: object) -> StageStatusOut:
        i = state.stage_index
        if i >= len(self.plan.stages):
            return StageStatusOut(index=i, name="", kind="", phase="done")
        stage = self.plan.stages[i]
        seg = self._segments.get(i)
        elapsed = 0.0 if state.stage_started_s is None else max(0.0, now - state.stage_started_s)
        fields: dict[str, object] = dict(
            index=i, name=stage.name, kind=stage_kind(stage), phase=state.phase,
            demo_index=state.demo_index, frame_index=state.frame_index if seg else -1,
            num_frames=seg.num_frames if seg else 0, elapsed_s=elapsed,
            timeout_s=self.timeout_s(i),
        )
        fields.update(extra)
        return StageStatusOut(**fields)  # type: ignore[arg-type]

    def _finish(
        self,
        state: MachineState,
        now: float,
        requested: np.ndarray | None,
        frame: VelocityFrame,
        no_command_reason: str,
        status: StageStatusOut,
        **outputs: object,
    ) -> tuple[MachineState, StepOutputs]:
        """Clamp the requested twist against the last command and package the step."""
        clamp = None
        if requested is None:
            velocity = None
            last = (0.0,) * self.dof
        else:
            prev = np.asarray(state.last_velocity, dtype=np.float64)
            if frame != state.last_frame or prev.shape != (self.dof,):
                # A twist in another frame is not comparable; ramp from rest.
                prev = np.zeros(self.dof)
            dt = self.params.limits.max_dt_s if state.last_time_s is None else now - state.last_time_s
            result = clamp_velocity(requested, prev, dt, self.params.limits)
            clamp = result.report
            if clamp.reason:
                velocity, last = None, (0.0,) * self.dof
                no_command_reason = clamp.reason
            else:
                velocity = tuple(float(x) for x in result.velocity)
                last = velocity
        state = msgspec.structs.replace(state, last_velocity=last, last_frame=frame, last_time_s=now)
        return state, StepOutputs(
            velocity=velocity,
            velocity_frame=frame,
            no_command_reason=no_command_reason,
            clamp=clamp,
            query_stage=self.query_stage(min(state.stage_index, len(self.plan.stages))),
            query_generation=state.reacquisitions,
            query_set=self.query_set(state),
            status=status,
            outcome=state.outcome,
            reason=state.reason,
            **outputs,  # type: ignore[arg-type]
        )

    def _enter_stage(self, state: MachineState, index: int) -> MachineState:
        """Reset the per-stage fields for stage `index` (not yet started)."""
        if index >= len(self.plan.stages):
            return msgspec.structs.replace(
                state, stage_index=index, stage_started_s=None, phase="done", demo_index=-1,
                frame_index=0, final_steps=0, frame_steps=0, still_since_s=None,
                lost_since_s=None, found_since_s=None, outcome="succeeded",
                reason=f"all {len(self.plan.stages)} stages done",
            )
        kind = stage_kind(self.plan.stages[index])
        phase = {"servo": "select", "force": "select", "gripper": "actuate",
                 "constant_motion": "move"}[kind]
        return msgspec.structs.replace(
            state, stage_index=index, stage_started_s=None, phase=phase, demo_index=-1,
            frame_index=0, final_steps=0, frame_steps=0, still_since_s=None, lost_since_s=None,
            found_since_s=None, best_error_px=math.inf, best_since_s=None, final_fallback=False,
        )

    # -------------------------------------------------------------------------------- step

    def step(self, state: MachineState, obs: Observation) -> tuple[MachineState, StepOutputs]:
        """One control step. Pure: the same (state, obs) always gives the same result."""
        now = float(obs.time_s)
        if not math.isfinite(now):
            # Without a time nothing can be rate-limited or timed out: stop, keep the state.
            return state, StepOutputs(
                velocity=None, no_command_reason=f"observation time is not finite ({now})",
                status=self._status(state, state.last_time_s or 0.0),
                query_stage=self.query_stage(min(state.stage_index, len(self.plan.stages))),
                query_generation=state.reacquisitions, query_set=self.query_set(state),
                outcome=state.outcome, reason=state.reason,
            )
        if state.outcome != "running" or state.stage_index >= len(self.plan.stages):
            if state.outcome == "running":
                state = self._enter_stage(state, len(self.plan.stages))
            return self._finish(state, now, None, "camera", f"run {state.outcome}",
                                self._status(state, now))
        i = state.stage_index
        stage = self.plan.stages[i]
        if state.stage_started_s is None:
            state = msgspec.structs.replace(state, stage_started_s=now)
        elapsed = now - state.stage_started_s  # type: ignore[operator]
        timeout = self.timeout_s(i)
        if elapsed > timeout:
            reason = (
                f"stage {i} ({stage_kind(stage)} {stage.name!r}) timed out after {elapsed:.1f} s "
                f"(limit {timeout:g} s) in phase {state.phase}"
            )
            if i in self._segments:
                reason += f", demo {state.demo_index} frame {state.frame_index}"
            state = self._fail(state, reason)
            return self._finish(state, now, None, "camera", reason, self._status(state, now))
        if isinstance(stage, (ServoStage, ForceStage)):
            return self._servo_step(state, obs, now, stage)
        if isinstance(stage, GripperStage):
            return self._gripper_step(state, obs, now, stage)
        return self._motion_step(state, now, stage)

    def _fail(self, state: MachineState, reason: str) -> MachineState:
        """A failed stage: the run fails, or (`RetryParams`) goes back to the servo stage
        before a failed servo/force stage while retries last."""
        i = state.stage_index
        back = [j for j in self._segments if j < i]
        if i in self._segments and back and state.retries < self.params.retry.max_retries:
            state = self._enter_stage(state, max(back))
            return msgspec.structs.replace(
                state, retries=state.retries + 1,
                last_failure=f"{reason}; retry {state.retries + 1} of "
                             f"{self.params.retry.max_retries} from stage {max(back)}")
        if state.retries:
            reason += f" (after {state.retries} retries; last: {state.last_failure})"
        return msgspec.structs.replace(state, outcome="failed", reason=reason)

    def _advance(self, state: MachineState) -> MachineState:
        return self._enter_stage(state, state.stage_index + 1)

    def _servo_step(
        self, state: MachineState, obs: Observation, now: float, stage: ServoStage | ForceStage
    ) -> tuple[MachineState, StepOutputs]:
        i = state.stage_index
        seg = self._segments[i]
        p = self.params
        # -- are the tracks usable at all?
        problem = ""
        if obs.points is None or obs.visibility is None:
            problem = "no tracks"
        elif obs.tracks_stage != i:
            problem = f"tracks are of stage {obs.tracks_stage}'s points, waiting for stage {i}'s"
        elif obs.tracks_time_s is None or not (now - obs.tracks_time_s <= p.max_track_age_s):
            problem = (f"tracks are stale (frame time {obs.tracks_time_s}, now {now:.3f}, "
                       f"limit {p.max_track_age_s:g} s)")
        else:
            points = np.asarray(obs.points, dtype=np.float64)
            vis = np.asarray(obs.visibility, dtype=np.float64)
            if points.shape != (seg.num_points, 2) or vis.shape != (seg.num_points,):
                problem = (f"tracks have shape points {points.shape}, visibility {vis.shape}; "
                           f"stage {i} has N = {seg.num_points} points")
        if problem:
            return self._finish(state, now, None, "camera", problem, self._status(state, now))

        # -- stage start: pick the demo to follow (appendix "Target selection").
        if state.phase == "select":
            choice = choose_nearest_demo(points, vis, seg.tracks[:, 0], seg.visibility[:, 0],
                                         p.targets)
            if choice.index < 0:
                reason = (f"no demo shares {p.targets.min_common_points} visible points with "
                          "the current detections")
                waited = now - state.stage_started_s  # type: ignore[operator]
                if waited > p.timeouts.select_s:
                    reason = (f"stage {i} ({stage.name!r}): {reason} for {waited:.1f} s "
                              "(its points are hidden or out of view)")
                    state = self._fail(state, reason)
                    return self._finish(state, now, None, "camera", reason,
                                        self._status(state, now))
                look = search_command(waited, p.search, self.dof)
                if look is None:
                    return self._finish(state, now, None, "camera", reason,
                                        self._status(state, now))
                return self._finish(state, now, look, "camera", "",
                                    self._status(state, now))
            start = start_progress(seg.num_frames)
            state = msgspec.structs.replace(state, phase=start.phase, demo_index=choice.index,
                                            frame_index=start.frame_index,
                                            final_steps=start.final_steps,
                                            frame_steps=start.frame_steps)

        if state.phase == "follow":
            goal = seg.tracks[state.demo_index, state.frame_index]
            goal_vis = seg.visibility[state.demo_index, state.frame_index]
        else:
            goal, goal_vis = seg.final_points, seg.final_visibility

        target_out = dict(stage_index=i, phase=state.phase, demo_index=state.demo_index,
                          frame_index=state.frame_index, goal_points=goal, goal_visibility=goal_vis)
        result = servo_velocity(points, vis, goal, goal_vis, seg.image_size, p.servo)
        if result.reason:
            return self._lost(state, now, stage, result.reason,
                              ServoTargetOut(used=np.zeros(seg.num_points, bool), **target_out))
        if state.lost_since_s is not None:
            # Found again: servo, and end the search once the points stay for after_s (a
            # glimpse between the fingers must not restart the look-around from its start).
            found = now if state.found_since_s is None else state.found_since_s
            if now - found >= p.search.after_s:
                state = msgspec.structs.replace(state, lost_since_s=None, found_since_s=None)
            else:
                state = msgspec.structs.replace(state, found_since_s=found)
        mask = result.selection.mask
        progress = ServoProgress(state.phase, state.frame_index, state.frame_steps,  # type: ignore[arg-type]
                                 state.final_steps)
        error = percentile_error_px(points, goal, mask,
                                    progress_error_percentile(progress, p.targets))
        action = result.velocity
        force_out = None
        force_ok = True
        if isinstance(stage, ForceStage):
            measured = math.nan if obs.force_z_n is None else float(obs.force_z_n)
            fc = force_p_control(measured, stage.target_force_n, p.force)
            force_out = ForceOut(target_n=stage.target_force_n, measured_n=measured, vz=fc.vz,
                                 within_tolerance=fc.within_tolerance)
            if fc.reason:
                return self._finish(
                    state, now, None, "camera", fc.reason, self._status(state, now, error_px=error),
                    servo_target=ServoTargetOut(used=mask, **target_out), force=force_out)
            action = apply_force_override(action, fc.vz)
            force_ok = fc.within_tolerance

        # -- progress (appendix "Target selection"; force gate from "Extracting motion").
        threshold = progress_threshold_px(progress, p.targets)
        status = self._status(state, now, error_px=error, threshold_px=threshold,
                              points_used=result.selection.count)
        state = self._watch_stall(state, now, error)
        state, settled = self._watch_settle(state, now, error)
        progress, done = advance_progress(progress, (error < threshold or settled) and force_ok,
                                          seg.num_frames)
        if (progress.phase, progress.frame_index) != (state.phase, state.frame_index):
            # A new goal: its error is not comparable with the last one's.
            state = msgspec.structs.replace(state, best_error_px=math.inf, best_since_s=None)
        state = msgspec.structs.replace(state, phase=progress.phase,
                                        frame_index=progress.frame_index,
                                        frame_steps=progress.frame_steps,
                                        final_steps=progress.final_steps)

        state_out, outputs = self._finish(
            state, now, camera_twist_from_action(action), "camera", "", status,
            servo_target=ServoTargetOut(used=mask, **target_out), force=force_out)
        if done:
            return self._advance_after(state_out, outputs)
        return state_out, outputs

    def _watch_stall(self, state: MachineState, now: float, error: float) -> MachineState:
        """`ReacquireParams`: note progress of the point error on this goal; after `after_s`
        without any, count a re-acquisition (the tracker finds the points again) and start
        watching afresh."""
        r = self.params.reacquire
        # The follow phase only: the final phase ends anyway as its threshold grows, and a
        # tracker restarted next to the goal would cost the precision it is converging to.
        if r.after_s <= 0.0 or state.phase != "follow" or not math.isfinite(error):
            return state
        if state.best_since_s is None or error < state.best_error_px * (1.0 - r.min_improvement):
            return msgspec.structs.replace(state, best_error_px=error, best_since_s=now)
        if now - state.best_since_s < r.after_s:
            return state
        return msgspec.structs.replace(state, best_error_px=math.inf, best_since_s=None,
                                       reacquisitions=state.reacquisitions + 1)

    def _watch_settle(self, state: MachineState, now: float, error: float
                      ) -> tuple[MachineState, bool]:
        """`TargetParams.final_settle_s`: note progress of the final phase's point error;
        True once none has come for that long (the phase ends as if its threshold were met).
        Shares the best-error fields with `_watch_stall`, which watches the follow phase only."""
        t = self.params.targets
        if t.final_settle_s <= 0.0 or state.phase != "final" or not math.isfinite(error):
            return state, False
        if state.best_since_s is None or error < state.best_error_px * (
                1.0 - t.final_settle_improvement):
            return msgspec.structs.replace(state, best_error_px=error, best_since_s=now), False
        return state, now - state.best_since_s >= t.final_settle_s

    def _advance_after(self, state: MachineState, outputs: StepOutputs
                       ) -> tuple[MachineState, StepOutputs]:
        """The stage just finished with this step's `outputs`: move to the next stage, and
        say so in the outputs (outcome, reason, which query set the tracker needs next)."""
        state = self._advance(state)
        return state, msgspec.structs.replace(
            outputs, outcome=state.outcome, reason=state.reason,
            query_stage=self.query_stage(state.stage_index), query_set=self.query_set(state))

    def _lost(self, state: MachineState, now: float, stage: ServoStage | ForceStage,
              reason: str, target: ServoTargetOut) -> tuple[MachineState, StepOutputs]:
        """A chosen demo's points went out of view (swept off the image, behind the gripper):
        zero velocity at once, then the look-around of the select phase (`SearchParams`),
        and the stage fails once they have been gone for `select_s`."""
        lost_since = now if state.lost_since_s is None else state.lost_since_s
        state = msgspec.structs.replace(state, lost_since_s=lost_since, found_since_s=None)
        p = self.params
        waited = now - lost_since
        fallback_s = p.reacquire.final_fallback_s
        if fallback_s > 0.0 and waited >= fallback_s and self.query_set(state) == "final":
            # The end-view set is not found from here: the stage's own set, for good. (The
            # loss is timed as the stage's, from when its points were lost: a final phase
            # entered within `search.after_s` of a loss in the follow phase falls back sooner.)
            state = msgspec.structs.replace(state, final_fallback=True)
        if waited > p.timeouts.select_s:
            reason = (f"stage {state.stage_index} ({stage.name!r}): lost its points for "
                      f"{waited:.1f} s ({reason})")
            state = self._fail(state, reason)
            return self._finish(state, now, None, "camera", reason, self._status(state, now),
                                servo_target=target)
        look = search_command(waited, p.search, self.dof)
        if look is None:
            return self._finish(state, now, None, "camera", reason, self._status(state, now),
                                servo_target=target)
        # An open-loop motion, not a servo target (the servo would find too few points).
        return self._finish(state, now, look, "camera", "", self._status(state, now))

    def _gripper_step(
        self, state: MachineState, obs: Observation, now: float, stage: GripperStage
    ) -> tuple[MachineState, StepOutputs]:
        g = self.params.gripper
        command = GripperCommandOut(action=stage.action, width_m=stage.target_width_m)
        width = math.nan if obs.gripper_width_m is None else float(obs.gripper_width_m)
        reached = math.isfinite(width) and abs(width - stage.target_width_m) <= g.width_tolerance_m
        still_since = state.still_since_s
        if obs.gripper_moving is False:
            still_since = now if still_since is None else still_since
        else:
            still_since = None
        elapsed = now - state.stage_started_s  # type: ignore[operator]
        stopped = (still_since is not None and elapsed >= g.min_actuation_s
                   and now - still_since >= g.still_s)
        state = msgspec.structs.replace(state, still_since_s=still_since)
        status = self._status(state, now)
        # Hold the arm still while the fingers move (rate-limited down to rest).
        state_out, outputs = self._finish(state, now, np.zeros(self.dof), "camera", "", status,
                                          gripper=command)
        if reached or stopped:
            return self._advance_after(state_out, outputs)
        return state_out, outputs

    def _motion_step(
        self, state: MachineState, now: float, stage: ConstantMotionStage
    ) -> tuple[MachineState, StepOutputs]:
        elapsed = now - state.stage_started_s  # type: ignore[operator]
        status = self._status(state, now)
        done = elapsed >= stage.duration_s
        requested = np.zeros(self.dof) if done else np.asarray(stage.velocity, dtype=np.float64)
        state_out, outputs = self._finish(state, now, requested, stage.frame, "", status)
        if done:
            return self._advance_after(state_out, outputs)
        return state_out, outputs
