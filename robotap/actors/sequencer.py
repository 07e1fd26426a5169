"""The sequencer actor: runs the motion plan's stage machine over tracks, gripper state and
force, and publishes what the stage wants: the servo target and the tracker's query set
(servo and force stages), gripper commands, the force phase, and open-loop motion commands
(constant-motion stages, holding still while the gripper moves), plus the stage status.

It steps on every tracks message and, when tracks stop coming, on its own `period_s` tick, so
stage timeouts fire even if the tracker is dead. When the plan ends it publishes the outcome
(`StageStatus.outcome` succeeded/failed with the reason) and returns.

With `control.ride_watch` on it also reads what the arm was sent, and leaves out of the stage
(occluded to the stage machine, weight 0 in the servo target) the points that stayed put in
the image while the camera moved sideways, far from their goals
(`algorithms.ride_watch`).
"""

from __future__ import annotations

import asyncio
from typing import Annotated

import msgspec
import numpy as np

from robotap import messages as m
from robotap import topics
from robotap.actors.base import Actor, ActorContext, Select
from robotap.algorithms.ride_watch import RideTrack, watch_riders, without_riders
from robotap.algorithms.stage_machine import (
    Observation,
    StageMachine,
    StageMachineParams,
    StepOutputs,
)
from robotap.arrays import pack
from robotap.log_limits import RateLimitedLog
from robotap.motion_plan import (
    ConstantMotionStage,
    ForceStage,
    GripperStage,
    MotionPlan,
    ServoStage,
    stage_kind,
)

# Loop passes the sequencer gives the servo -> arm chain before stepping the stage machine
# (measured in the sim at 320x240: 1 pass p99 6.0-7.0 ms, 4 passes 3.7-3.8 ms).
YIELDS_BEFORE_STEP = 4
# The longest time between two tracks messages over which the ride watch integrates the
# arm's last command (s): two control periods at 10 Hz and a margin. A longer gap counts
# as this long (the arm's watchdog stops it when commands stop).
_RIDE_MAX_GAP_S = 0.25


class SequencerConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """period_s: step this often when tracks stop coming.
    tracks_timeout_s: during a servo or force stage, no tracks for this long ends the run as
        failed ("tracker silent"); the arm has long been stopped by its watchdog by then."""

    period_s: Annotated[float, msgspec.Meta(gt=0, le=1.0)] = 0.1
    tracks_timeout_s: Annotated[float, msgspec.Meta(gt=0, le=600.0)] = 3.0


def tare_stages(plan: MotionPlan) -> set[int]:
    """Indices of the stages that follow a gripper close (and the constant-motion lift right
    after it, if any): where the held object hangs free and the F/T sensor can be tared."""
    out = set()
    for i, stage in enumerate(plan.stages):
        if isinstance(stage, GripperStage) and stage.action == "close":
            j = i + 1
            if j < len(plan.stages) and isinstance(plan.stages[j], ConstantMotionStage):
                j += 1
            if j < len(plan.stages):
                out.add(j)
    return out


class SequencerActor(Actor):
    inputs = (topics.TRACKS, topics.GRIPPER_STATE, topics.WRENCH, topics.ARM_COMMAND)
    outputs = (topics.SERVO_TARGET, topics.TRACKER_QUERY, topics.STAGE_STATUS,
               topics.GRIPPER_COMMAND, topics.FORCE_PHASE, topics.MOTION_COMMAND, topics.FT_TARE)

    def __init__(self, name: str, ctx: ActorContext, plan: MotionPlan,
                 params: StageMachineParams, cfg: SequencerConfig) -> None:
        super().__init__(name, ctx)
        self.plan = plan
        self.machine = StageMachine(plan, params)
        self.cfg = cfg
        self.state = self.machine.initial_state()
        self.outcome = "running"
        self.reason = ""
        self.failed = False
        self._last_gripper_cmd: tuple[int, str] | None = None
        self._last_status: tuple | None = None
        self.tracks_dropped = 0
        # Stages at whose start the F/T sensor is tared: right after a close and its lift
        # (the held object in free air), so its weight never reads as contact force.
        self._tare_at = tare_stages(plan)
        self._tared: set[int] = set()
        self._warn = RateLimitedLog(self.log)
        # The ride watch: its memory, the arm's commands (subscribed when it is on), the
        # capture time of the last tracks it saw, the query set the tracker was last asked
        # for, and the servo goals last published (stage, [N, 2] px).
        self._rides = RideTrack()
        self._arm = None
        self._last_capture_ns: int | None = None
        self._query_key: tuple = (0, 0, "stage")
        self._goals: tuple[int, np.ndarray] | None = None
        self.riders_found = 0  # points the ride watch left out, over the run

    async def run(self) -> None:
        gripper = self.subscribe(topics.GRIPPER_STATE)
        wrench = self.subscribe(topics.WRENCH)
        if self.machine.params.ride_watch.after_m > 0:
            self._arm = self.subscribe(topics.ARM_COMMAND)
        sel = Select(self.clock, tracks=self.subscribe(topics.TRACKS))
        period_ns = int(self.cfg.period_s * 1e9)
        self.publish(topics.TRACKER_QUERY, m.QuerySelection(
            stamp_ns=self.now_ns(), source=self.name, stage=self._query(self.machine.query_stage(0))))
        last_tracks_ns = self.now_ns()
        try:
            while self.outcome == "running":
                got = await sel.wait(self.now_ns() + period_ns)
                if "tracks" in got:
                    last_tracks_ns = self.now_ns()
                    # The servo woke on the same tracks and its command is on its way to the
                    # arm: let that run first, the stage machine's step is not on the
                    # capture-to-command path (its target is for the next frame). A wake-up
                    # through a Select takes two hops of the loop, so yield a few times.
                    for _ in range(YIELDS_BEFORE_STEP):
                        await asyncio.sleep(0)
                elif self._needs_tracks() and (
                        self.now_ns() - last_tracks_ns > self.cfg.tracks_timeout_s * 1e9):
                    self._fail(f"tracker silent: no tracks for {self.cfg.tracks_timeout_s:g} s "
                               f"in stage {self.state.stage_index}")
                    break
                # A tick without new tracks passes none: stepping on the same tracks twice
                # would count as progress along the demo.
                obs = self._observe(got.get("tracks"), gripper.latest(), wrench.latest())
                self.state, out = self.machine.step(self.state, obs)
                self._publish(out, got.get("tracks"))
        finally:
            sel.close()

    def _needs_tracks(self) -> bool:
        i = self.state.stage_index
        return i < len(self.plan.stages) and isinstance(self.plan.stages[i],
                                                        (ServoStage, ForceStage))

    def _fail(self, reason: str) -> None:
        self.outcome, self.reason, self.failed = "failed", reason, True
        self.log.error("plan failed: %s", reason)
        i = self.state.stage_index
        stage = self.plan.stages[i]
        self.publish(topics.STAGE_STATUS, m.StageStatus(
            stamp_ns=self.now_ns(), source=self.name, stage=i, name=stage.name,
            kind=stage_kind(stage), outcome="failed", reason=reason))

    def _tracks_fit(self, tracks: m.PointTracks) -> bool:
        """Whether `tracks` are of a servo/force stage of this plan with its number of points;
        others (a stranger's, a corrupted sender's) are dropped and counted, never stepped on."""
        i = tracks.stage
        seg = getattr(self.plan.stages[i], "segment", None) if 0 <= i < len(self.plan.stages) \
            else None
        if seg is not None and len(tracks.points.shape) == 2 and (
                tracks.points.shape[0] == seg.shape[2]):
            return True
        self.tracks_dropped += 1
        self._warn.warn("tracks", "dropped tracks from %r: stage %d with %s points does not fit "
                        "the plan", tracks.source, i, tracks.points.shape[:1])
        return False

    @staticmethod
    def _query(stage: int | None) -> int:
        return -1 if stage is None else stage

    def _observe(self, tracks: m.PointTracks | None, grip: m.GripperState | None,
                 wrench: m.Wrench | None) -> Observation:
        kw = {}
        if tracks is not None and not self._tracks_fit(tracks):
            tracks = None
        if tracks is not None:
            points, vis, _ = tracks.arrays()
            if self._arm is not None:
                vis = self._watch_riders(tracks, points, vis)
            kw.update(points=points, visibility=vis, tracks_time_s=tracks.capture_ns / 1e9,
                      tracks_stage=tracks.stage)
        if grip is not None:
            kw.update(gripper_width_m=grip.width_m, gripper_moving=grip.moving)
        if wrench is not None:
            kw.update(force_z_n=float(wrench.force[2]))
        return Observation(time_s=self.now_ns() / 1e9, **kw)

    def _watch_riders(self, tracks: m.PointTracks, points: np.ndarray,
                      vis: np.ndarray) -> np.ndarray:
        """Feed the ride watch these tracks; `vis` with the stage's riders occluded."""
        sent = self._arm.latest() if self._arm is not None else None
        last, self._last_capture_ns = self._last_capture_ns, tracks.capture_ns
        gap_s = 0.0 if last is None else min(max(0.0, (tracks.capture_ns - last) * 1e-9),
                                              _RIDE_MAX_GAP_S)
        moved = np.zeros(2) if sent is None or len(sent.twist) < 2 else \
            np.asarray(sent.twist[:2], np.float64) * gap_s
        key = self._ride_key(tracks.stage)
        goals = self._goals[1] if self._goals is not None and self._goals[0] == tracks.stage \
            and self._goals[1].shape == points.shape else None
        params = self.machine.params.ride_watch
        self._rides, new = watch_riders(self._rides, key, points, vis >= 0.5, goals, moved,
                                        params)
        if new.any():
            self.riders_found += int(new.sum())
            self.log.info("stage %d: %d points ride with the camera (moved < %g px while it "
                          "moved %g m sideways) %g px or more from their goals: left out of "
                          "the stage", tracks.stage, int(new.sum()), params.still_px,
                          params.after_m, params.min_error_px)
        return without_riders(vis, self._rides, key)

    def _ride_key(self, stage: int) -> tuple:
        """What the ride watch's memory of `stage` is for: the query set the tracker was
        last asked for (stage, generation, set) when it is that stage's, else the stage alone
        (the tracker switches a frame late)."""
        return self._query_key if self._query_key[0] == stage else (stage, None, None)

    def _publish(self, out: StepOutputs, tracks: m.PointTracks | None) -> None:
        now = self.now_ns()
        seq = tracks.frame_seq if tracks is not None else -1
        self._query_key = (self._query(out.query_stage), out.query_generation, out.query_set)
        self.publish(topics.TRACKER_QUERY, m.QuerySelection(
            stamp_ns=now, source=self.name, stage=self._query(out.query_stage),
            generation=out.query_generation, queries=out.query_set))
        st = out.status
        if st.index in self._tare_at and st.index not in self._tared:
            self._tared.add(st.index)
            self.publish(topics.FT_TARE, m.TareRequest(stamp_ns=now, source=self.name,
                                                       stage=st.index))
        stage = self.plan.stages[st.index] if 0 <= st.index < len(self.plan.stages) else None
        if out.servo_target is not None:
            t = out.servo_target
            goal = np.asarray(t.goal_points, np.float32)
            weight = np.asarray(t.goal_visibility, np.float32)
            unseen = ~np.isfinite(goal).all(axis=1)
            goal = np.where(unseen[:, None], 0.0, goal).astype(np.float32)
            weight = np.where(unseen, 0.0, weight).astype(np.float32)
            if self._arm is not None:
                self._goals = (t.stage_index, np.where(unseen[:, None], np.nan, goal))
                weight = without_riders(weight, self._rides, self._ride_key(t.stage_index))
            ids = stage.segment.arrays().point_ids if stage is not None else np.arange(len(goal))
            self.publish(topics.SERVO_TARGET, m.ServoTarget(
                stamp_ns=now, frame_seq=seq, source=self.name, stage=t.stage_index,
                phase=t.phase if t.phase in ("select", "follow", "final") else "follow",
                demo=t.demo_index, demo_frame=t.frame_index, goal=pack(goal),
                weight=pack(weight), point_ids=pack(np.asarray(ids, np.int32))))
        elif out.velocity is not None and out.velocity_frame == "camera":
            self.publish(topics.MOTION_COMMAND, m.VelocityCommand(
                stamp_ns=now, frame_seq=seq, source=self.name, twist=list(out.velocity),
                frame="camera", reason=f"plan: {st.kind} {st.name}"))
        if out.gripper is not None and self._last_gripper_cmd != (st.index, out.gripper.action):
            self._last_gripper_cmd = (st.index, out.gripper.action)
            self.publish(topics.GRIPPER_COMMAND, m.GripperCommand(
                stamp_ns=now, source=self.name, action="width", width_m=out.gripper.width_m,
                stage=st.index))
        force_stage = isinstance(stage, ForceStage) and out.outcome == "running"
        self.publish(topics.FORCE_PHASE, m.ForcePhase(
            stamp_ns=now, source=self.name, active=force_stage,
            target_n=stage.target_force_n if force_stage else 0.0, stage=st.index))
        key = (st.index, st.phase, st.frame_index, out.outcome)
        if key != self._last_status:  # status is an event stream: publish changes only
            self._last_status = key
            self.publish(topics.STAGE_STATUS, m.StageStatus(
                stamp_ns=now, frame_seq=seq, source=self.name, stage=st.index, name=st.name,
                kind=st.kind, phase=st.phase, demo=st.demo_index, demo_frame=st.frame_index,
                error_px=st.error_px, threshold_px=st.threshold_px, outcome=out.outcome,
                reason=out.reason))
        if out.outcome != "running":
            self.outcome, self.reason = out.outcome, out.reason
            self.failed = out.outcome == "failed"
            self.log.info("plan %s: %s", out.outcome, out.reason)
