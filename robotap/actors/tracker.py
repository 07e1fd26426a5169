"""The tracker actor: runs the plan's active query set of the current stage on the newest
camera frame (latest-wins: never a queue of stale frames) and publishes the tracks with the
frame's capture time and sequence number.

The sequencer says which stage's query set to run (`TRACKER_QUERY`): the stage's features,
or in its final phase its segment's final features where the plan has them; switching sets
calls `Tracker.set_queries`, which resets the online state of the points. In simulation the step
runs on the loop (the simulated clock cannot move while it computes, so runs are
deterministic); on a robot it runs in a worker thread so the loop keeps serving the arm.

`latency_s` (simulation's `sim.perception_latency_s`) holds each step's tracks back until
that long after the frame's capture on the actor's clock, so the simulated world moves on
meanwhile as it would while a real tracker computes; "measured" holds them for the step's
own compute time.
"""

from __future__ import annotations

import asyncio
import time
from typing import Literal

import msgspec

from robotap import messages as m
from robotap import topics
from robotap.actors.base import Actor, ActorContext
from robotap.algorithms.stage_machine import QuerySet
from robotap.log_limits import RateLimitedLog
from robotap.motion_plan import ForceStage, MotionPlan, ServoStage, check_tracker
from robotap.tracking.protocol import Tracker


class TrackerActor(Actor):
    inputs = (topics.CAMERA_FRAME, topics.TRACKER_QUERY)
    outputs = (topics.TRACKS,)

    def __init__(self, name: str, ctx: ActorContext, tracker: Tracker, plan: MotionPlan,
                 in_thread: bool = True, latency_s: float | Literal["measured"] = 0.0) -> None:
        super().__init__(name, ctx)
        # A plan's query features only mean something to the tracker that made them.
        check_tracker(plan, tracker.name, tracker.fingerprint())
        self.tracker = tracker
        self.plan = plan
        self.in_thread = in_thread
        if latency_s != "measured" and not (isinstance(latency_s, int | float)
                                            and 0.0 <= latency_s < float("inf")):
            raise ValueError(f"tracker latency_s must be seconds >= 0 or 'measured'; got "
                             f"{latency_s!r}")
        self.latency_s = latency_s
        self.active_stage = -1
        self.active_generation = 0
        self.active_queries: QuerySet = "stage"
        self._ids = None
        self.frames_tracked = 0
        self.compute_ns_total = 0
        self.dropped: dict[str, int] = {}
        self._warn = RateLimitedLog(self.log)

    def _query_problem(self, stage_index: int, queries: QuerySet = "stage") -> str:
        if stage_index >= len(self.plan.stages):
            return f"stage {stage_index} is not in the plan ({len(self.plan.stages)} stages)"
        stage = self.plan.stages[stage_index]
        if not isinstance(stage, ServoStage | ForceStage):
            return f"stage {stage_index} ({stage.name}) has no query set to track"
        if queries == "final" and stage.segment.final_features is None:
            return f"stage {stage_index} ({stage.name}) has no final query set"
        return ""

    def _drop(self, kind: str, msg: str, *args: object) -> None:
        """Bus input that decodes but does not fit the plan: dropped and counted (never a
        crash that would spend the restart budget)."""
        self.dropped[kind] = self.dropped.get(kind, 0) + 1
        self._warn.warn(kind, msg, *args)

    def _activate(self, stage_index: int, generation: int = 0,
                  queries: QuerySet = "stage") -> None:
        """Run stage `stage_index`'s query set `queries` (callers check `_query_problem`
        first). The final set is the same points (same ids and order), queried elsewhere."""
        stage = self.plan.stages[stage_index]
        final = queries == "final"
        self.tracker.set_queries(stage.segment.final_features if final else stage.segment.features)
        self._ids = stage.segment.arrays().point_ids
        again = stage_index == self.active_stage
        back = again and self.active_queries == "final" and not final
        self.active_stage = stage_index
        self.active_generation = generation
        self.active_queries = queries
        what = ("finding from the demos' end views" if final
                else "back to the stage's own queries: finding" if back
                else "finding again" if again else "tracking")
        self.log.info("%s %d points of stage %d (%s)", what, len(self._ids), stage_index,
                      stage.name)

    async def run(self) -> None:
        frames = self.subscribe(topics.CAMERA_FRAME)
        queries = self.subscribe(topics.TRACKER_QUERY)
        async for frame in frames:
            selection = queries.latest()
            if selection is None or selection.stage < 0:
                continue
            wanted = (selection.stage, selection.generation, selection.queries)
            if wanted != (self.active_stage, self.active_generation, self.active_queries):
                problem = self._query_problem(selection.stage, selection.queries)
                if problem:
                    self._drop("query", "ignored a query selection from %r: %s",
                               selection.source, problem)
                    continue
                # Another stage, a new generation of the same stage, or its other query set:
                # the tracker finds the points again from scratch.
                self._activate(*wanted)
            image = frame.image()
            want = self.plan.stages[self.active_stage].segment.image_size
            if image.shape[:2] != tuple(want):
                self._drop("frame", "dropped frame %d from %r: %dx%d, the plan's images are "
                           "%dx%d", frame.frame_seq, frame.source, image.shape[1],
                           image.shape[0], want[1], want[0])
                continue
            t0 = time.monotonic_ns()
            if self.in_thread:
                points, vis = await asyncio.to_thread(self.tracker.step, image)
            else:
                points, vis = self.tracker.step(image)
            compute = time.monotonic_ns() - t0
            delay_ns = compute if self.latency_s == "measured" else round(self.latency_s * 1e9)
            wall_origin = frame.wall_ns
            if delay_ns > 0:
                t_hold = time.monotonic_ns()
                await self.clock.sleep_until(frame.capture_ns + delay_ns)
                # Simulated latency: the simulator runs the pipeline one stage at a time, so
                # the wall time between this frame's read and the step's start (the previous
                # tracks' chain ran meanwhile) and the hold itself are artefacts, not the
                # runtime's latency. The latency figure then counts from the step's start,
                # hold excluded: what follows the tracker.
                wall_origin = t0 + (time.monotonic_ns() - t_hold)
            self.frames_tracked += 1
            self.compute_ns_total += compute
            msg = m.PointTracks.build(
                points, vis, self._ids, stamp_ns=self.now_ns(), frame_seq=frame.frame_seq,
                capture_ns=frame.capture_ns, stage=self.active_stage, source=self.name,
                compute_ns=compute)
            self.publish(topics.TRACKS, msgspec.structs.replace(
                msg, wall_ns=wall_origin))
