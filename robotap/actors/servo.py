"""The servo actor: one visual-servo step per tracks message, towards the sequencer's target.

During servo and force stages it runs `algorithms.servo.servo_velocity` on the tracks and the
newest target of the same stage, and publishes the camera twist (the servo law's action frame
is the negated camera twist). During the plan's open-loop stages (the sequencer's motion
commands are newer than its targets) it relays those. Every command carries the capture time
of the frame it derives from, so the arm can refuse commands built on stale tracks.
With `rotation_watch` on, a stage whose points do not turn with the rotation sent gets no
more rotation (`algorithms.rotation_watch`). With `contact_guard_n` set, a servo command
that would push harder into a contact than that (the newest F/T wrench) is cut back
(`algorithms.contact_guard`).
"""

from __future__ import annotations

import numpy as np

from robotap import messages as m
from robotap import topics
from robotap.actors.base import Actor, ActorContext, Select
from robotap.algorithms.contact_guard import guard_contact
from robotap.algorithms.jacobian import camera_twist_from_action
from robotap.algorithms.rotation_watch import RotationWatch, WatchTrack, follow_frame, servoed
from robotap.algorithms.servo import ServoParams, servo_velocity
from robotap.arrays import unpack

# The longest time between two servoed frames that the rotation watch compares (s): two
# control periods at 10 Hz and a margin.
_WATCH_MAX_GAP_S = 0.25


class ServoActor(Actor):
    inputs = (topics.TRACKS, topics.SERVO_TARGET, topics.MOTION_COMMAND, topics.WRENCH,
              topics.ARM_COMMAND)
    outputs = (topics.SERVO_COMMAND,)

    def __init__(self, name: str, ctx: ActorContext, params: ServoParams,
                 image_size: tuple[int, int]) -> None:
        super().__init__(name, ctx)
        self.params = params
        self.image_size = image_size
        self.last_reason = ""
        self.commands = 0
        self.guarded = 0  # servo commands the contact guard cut back
        self._wrench = None  # the F/T subscription, when the guard is on
        self._arm = None  # what the arm was sent, when the rotation watch is on
        # (wall_ns of the frame, tracker compute ns) of the command being built.
        self._latency_origin = (-1, 0)
        # The rotation watch's track of the current stage, and which stage that is.
        self._watch = WatchTrack()
        self._watch_stage = -1
        self.held_stages = 0  # stages whose rotation was held

    async def run(self) -> None:
        targets = self.subscribe(topics.SERVO_TARGET)
        if self.params.contact_guard_n > 0:
            self._wrench = self.subscribe(topics.WRENCH)
        if self.params.rotation_watch.after_rad > 0:
            self._arm = self.subscribe(topics.ARM_COMMAND)
        sel = Select(self.clock, tracks=self.subscribe(topics.TRACKS),
                     motion=self.subscribe(topics.MOTION_COMMAND))
        try:
            while True:
                got = await sel.wait()
                target = targets.latest()
                motion = got.get("motion")
                if motion is not None and (target is None or motion.stamp_ns > target.stamp_ns):
                    self._send(list(motion.twist), capture_ns=-1, frame_seq=-1,
                               reason=motion.reason or "plan motion")
                    # The camera moves under a command the rotation watch does not judge.
                    self._watch = self._watch._replace(last=None)
                    self._latency_origin = (-1, 0)
                tracks = got.get("tracks")
                if tracks is not None and target is not None:
                    latest_motion = sel.subs["motion"].latest()
                    if latest_motion is None or target.stamp_ns >= latest_motion.stamp_ns:
                        self._servo(tracks, target)
        finally:
            sel.close()

    def _servo(self, tracks: m.PointTracks, target: m.ServoTarget) -> None:
        dof = self.params.law.dof
        self._latency_origin = (tracks.wall_ns, tracks.compute_ns)
        if tracks.stage != target.stage:
            self._send([0.0] * dof, tracks.capture_ns, tracks.frame_seq,
                       f"tracks are of stage {tracks.stage}, target of stage {target.stage}")
            return
        points, vis, ids = tracks.arrays()
        goal = unpack(target.goal, what="ServoTarget.goal")
        weight = unpack(target.weight, what="ServoTarget.weight")
        if goal.shape[0] != points.shape[0]:
            self._send([0.0] * dof, tracks.capture_ns, tracks.frame_seq,
                       f"{points.shape[0]} tracked points, {goal.shape[0]} goal points")
            return
        result = servo_velocity(points, vis, goal, weight, self.image_size, self.params)
        velocity = result.velocity
        if self.params.rotation_watch.after_rad > 0.0:
            velocity = self._watch_rotation(tracks, target, points, vis, ids, velocity)
        twist = camera_twist_from_action(velocity)
        reason = result.reason or "servo"
        if self.rotation.held:
            reason += "; rotation held (the points do not turn with the camera)"
        wrench = self._wrench.latest() if self._wrench is not None else None
        if wrench is not None:
            twist, guarded = guard_contact(twist, np.asarray(wrench.force),
                                           self.params.contact_guard_n,
                                           self.params.contact_backoff_mps_per_n)
            if guarded:
                self.guarded += 1
                reason += f"; contact guard ({np.linalg.norm(wrench.force):.1f} N)"
        self._send(twist.tolist(), tracks.capture_ns, tracks.frame_seq, reason)

    @property
    def rotation(self) -> RotationWatch:
        """The rotation watch's verdict on the current stage."""
        return self._watch.verdict

    def _watch_rotation(self, tracks: m.PointTracks, target: m.ServoTarget, points: np.ndarray,
                        vis: np.ndarray, ids: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """Feed the rotation watch this frame (`algorithms.rotation_watch.follow_frame`) and
        return `velocity` with rz (the last entry, for 4 and 6 DoF) zeroed once it holds."""
        if tracks.stage != self._watch_stage:
            self._watch, self._watch_stage = WatchTrack(), tracks.stage
        key = (tracks.stage, target.phase)
        seen = vis >= 0.5
        # What the arm was sent (after its speed and acceleration limits), where there is an
        # arm actor; else the watch judges by what this actor asked for.
        sent = self._arm.latest() if self._arm is not None else None
        sent_rz = -float(sent.twist[-1]) if sent is not None else None
        self._watch, held_now = follow_frame(self._watch, key, tracks.capture_ns, ids[seen],
                                             points[seen], sent_rz, _WATCH_MAX_GAP_S,
                                             self.params.rotation_watch)
        if held_now:
            self.held_stages += 1
            self.log.info("stage %d: rotation held for the rest of the stage: its points "
                          "turned %.2f of the %.2f rad sent", tracks.stage,
                          self.rotation.followed_rad, self.rotation.commanded_rad)
        velocity = np.array(velocity, dtype=np.float64)
        if self.rotation.held:
            velocity[-1] = 0.0
        self._watch = servoed(self._watch, key, tracks.capture_ns, ids[seen], points[seen],
                              velocity[-1])
        return velocity

    def _send(self, twist: list[float], capture_ns: int, frame_seq: int, reason: str) -> None:
        self.last_reason = reason
        self.commands += 1
        wall_ns, compute_ns = self._latency_origin
        self.publish(topics.SERVO_COMMAND, m.VelocityCommand(
            stamp_ns=self.now_ns(), frame_seq=frame_seq, source=self.name, wall_ns=wall_ns,
            twist=[float(x) for x in np.asarray(twist)], frame="camera", capture_ns=capture_ns,
            compute_ns=compute_ns, reason=reason))
