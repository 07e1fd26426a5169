"""The monitor actor: streams what the robot sees and does to Rerun (`robotap.rerun_view`).

It never slows the control loop: the actor only copies the newest messages into a small
bounded queue (dropping, and counting, when the logging thread falls behind) and a worker
thread does all Rerun work. Camera images are thinned to `max_image_hz`.
"""

from __future__ import annotations

import asyncio
import math
import queue
import re
import threading
from pathlib import Path

import numpy as np

from robotap import topics
from robotap.actors.base import Actor, ActorContext, Select
from robotap.arrays import unpack
from robotap.rerun_view import RerunConfig, RerunLog


class MonitorActor(Actor):
    inputs = (topics.CAMERA_FRAME, topics.TRACKS, topics.SERVO_TARGET, topics.STAGE_STATUS,
              topics.ARM_COMMAND, topics.WRENCH, topics.FORCE_COMMAND, topics.SERVO_COMMAND)

    def __init__(self, name: str, ctx: ActorContext, cfg: RerunConfig, run_dir: Path) -> None:
        super().__init__(name, ctx)
        self.cfg = cfg
        self.run_dir = run_dir
        self.dropped = 0
        self.logged = 0
        self.recording_path: Path | None = None
        self._queue: queue.Queue = queue.Queue(maxsize=32)
        self._thread: threading.Thread | None = None
        self._log: RerunLog | None = None
        self._last_reasons = ("", "")

    def _offer(self, item: tuple) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    async def run(self) -> None:
        if self._log is None:
            self._log = RerunLog(self.cfg, self.run_dir)
            self._thread = threading.Thread(target=self._worker, name="rerun-log", daemon=True)
            self._thread.start()
        sel = Select(self.clock, frame=self.subscribe(topics.CAMERA_FRAME),
                     tracks=self.subscribe(topics.TRACKS),
                     status=self.subscribe(topics.STAGE_STATUS),
                     arm=self.subscribe(topics.ARM_COMMAND))
        targets = self.subscribe(topics.SERVO_TARGET)
        wrench = self.subscribe(topics.WRENCH)
        force = self.subscribe(topics.FORCE_COMMAND)
        servo_cmd = self.subscribe(topics.SERVO_COMMAND)
        min_image_ns = int(1e9 / self.cfg.max_image_hz)
        last_image_ns = -(1 << 62)
        try:
            while True:
                got = await sel.wait()
                if (frame := got.get("frame")) is not None:
                    if frame.capture_ns - last_image_ns >= min_image_ns:
                        last_image_ns = frame.capture_ns
                        # Copy: the worker outlives the message buffer's other readers.
                        self._offer(("image", frame.capture_ns, frame.frame_seq,
                                     np.array(frame.image())))
                if (tracks := got.get("tracks")) is not None:
                    self._offer(("tracks", tracks, targets.latest()))
                if (status := got.get("status")) is not None:
                    self._offer(("status", status))
                if (arm := got.get("arm")) is not None:
                    self._offer(("arm", arm, wrench.latest(), force.latest(),
                                 servo_cmd.latest()))
        finally:
            sel.close()

    def _worker(self) -> None:
        log = self._log
        while True:
            item = self._queue.get()
            if item is None:
                return
            try:
                self._log_item(log, item)
                self.logged += 1
            except Exception:  # a viewer problem must never take the robot down
                self.log.exception("rerun logging failed")

    def _log_item(self, log: RerunLog, item: tuple) -> None:
        kind = item[0]
        if kind == "image":
            _, t, seq, image = item
            log.at(t, seq)
            log.image(image)
        elif kind == "tracks":
            _, tracks, target = item
            log.at(tracks.capture_ns, tracks.frame_seq)
            points, vis, _ = tracks.arrays()
            goals = None
            if target is not None and target.stage == tracks.stage:
                goal = unpack(target.goal)
                weight = unpack(target.weight)
                if goal.shape == points.shape:
                    seen = (vis > 0.5) & (weight > 0.5)
                    points, goals = points[seen], goal[seen]
                    if goals.size:
                        err = np.linalg.norm(points - goals, axis=1)
                        log.scalar("plots/error_px/p30", float(np.percentile(err, 30)))
                        log.scalar("plots/error_px/median", float(np.median(err)))
            if goals is None:
                points = points[vis > 0.5]
            log.overlay(points, goals)
            if tracks.wall_ns >= 0:
                log.scalar("plots/latency_ms/tracker_compute", tracks.compute_ns / 1e6)
        elif kind == "status":
            (_, st) = item
            log.at(st.stamp_ns)
            text = f"stage {st.stage} {st.kind} {st.name!r}: {st.phase}"
            if st.demo >= 0:
                text += f", demo {st.demo} frame {st.demo_frame}"
            if st.outcome != "running":
                text += f" -> {st.outcome.upper()} {st.reason}"
            log.stage(text, "WARN" if st.outcome == "failed" else "INFO")
            if not math.isnan(st.threshold_px):
                log.scalar("plots/error_px/threshold", st.threshold_px)
        elif kind == "arm":
            _, cmd, wrench, force, servo = item
            log.at(cmd.stamp_ns)
            reasons = (cmd.reason, servo.reason if servo is not None else "")
            # Why the arm does what it does, when that changes (ages and counts aside).
            key = tuple(re.sub(r"[\d.]+", "#", r) for r in reasons)
            if key != self._last_reasons:
                self._last_reasons = key
                log.text("commands", f"arm: {reasons[0]} | servo: {reasons[1]}")
            for axis, value in zip(("vx", "vy", "vz", "wz", "w5", "w6"), cmd.twist, strict=False):
                log.scalar(f"plots/velocity/{axis}", value)
            if wrench is not None:
                log.scalar("plots/force/fz", wrench.force[2])
            if force is not None and force.active:
                log.scalar("plots/force/target", force.target_n)

    async def on_stop(self) -> None:
        await self.finish()

    async def finish(self) -> Path | None:
        """Drain the queue, close the recording (renaming the .partial file), return its path."""
        if self._thread is None:
            return self.recording_path
        self._queue.put(None)
        await asyncio.to_thread(self._thread.join, 30.0)
        self._thread = None
        self.recording_path = self._log.close() if self._log else None
        self._log = None
        return self.recording_path

