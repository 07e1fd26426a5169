"""The recorder actor: records kinesthetic demos on the real robot path, as in the paper
("we move the robot via the Franka cuff ... we used a keyboard to open and close the gripper").

At every camera frame while recording it samples the arm state (`Arm.read()`), the newest
gripper state and wrench, and keeps them with the frame; keys (from a terminal, or any
`keys` async iterator in tests) drive it:

    r  start / stop a recording (stop writes the demo)     g  toggle the gripper
    x  discard the current recording                       q  quit

Demos are written in robotap's demo format (`robotap/demo_format.py`, atomic), the same
files the simulated recorder writes, as `<out_dir>/<task>_<NNNN>.npz`.
"""

from __future__ import annotations

import asyncio
import sys
from collections.abc import AsyncIterator
from pathlib import Path

import msgspec
import numpy as np

from robotap import messages as m
from robotap import topics
from robotap.actors.base import Actor, ActorContext, Select
from robotap.demo_format import Demo, list_demos, make_metadata, write_demo
from robotap.drivers.protocols import Arm


class RecorderConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The `[recorder]` table."""

    out_dir: str = "demos/real"
    task: str = "task"
    # Gripper widths (m) the `g` key toggles between.
    open_width_m: float = 0.085
    closed_width_m: float = 0.0
    max_frames: int = 6000


async def terminal_keys() -> AsyncIterator[str]:
    """Single characters typed on stdin (one per line if stdin is not a terminal)."""
    loop = asyncio.get_running_loop()
    while True:
        line = await loop.run_in_executor(None, sys.stdin.readline)
        if not line:
            return
        for ch in line.strip():
            yield ch


class RecorderActor(Actor):
    inputs = (topics.CAMERA_FRAME, topics.GRIPPER_STATE, topics.WRENCH)
    outputs = (topics.GRIPPER_COMMAND,)

    def __init__(self, name: str, ctx: ActorContext, arm: Arm, cfg: RecorderConfig,
                 keys: AsyncIterator[str] | None = None) -> None:
        super().__init__(name, ctx)
        self.arm = arm
        self.cfg = cfg
        self.keys = keys
        self.recording = False
        self.gripper_closed = False
        self.written: list[Path] = []
        self._rows: list[tuple] = []
        self._frames: list[np.ndarray] = []

    async def run(self) -> None:
        gripper = self.subscribe(topics.GRIPPER_STATE)
        wrench = self.subscribe(topics.WRENCH)
        frames = self.subscribe(topics.CAMERA_FRAME)
        keys = self.keys if self.keys is not None else terminal_keys()
        key_queue: asyncio.Queue[str | None] = asyncio.Queue()

        async def pump() -> None:
            async for k in keys:
                await key_queue.put(k)
            await key_queue.put(None)

        pump_task = asyncio.create_task(pump())
        sel = Select(self.clock, frame=frames, key=_QueueInbox(key_queue))
        self.log.info("recorder ready: r = start/stop, g = gripper, x = discard, q = quit")
        try:
            while True:
                got = await sel.wait()
                if "frame" in got and self.recording:
                    await self._sample(got["frame"], gripper.latest(), wrench.latest())
                if "key" in got:
                    key = got["key"]
                    if key is None or key == "q":
                        if self.recording:
                            self._finish()
                        return
                    self._on_key(key)
        finally:
            sel.close()
            pump_task.cancel()

    def _on_key(self, key: str) -> None:
        if key == "r":
            if self.recording:
                self._finish()
            else:
                self.recording, self._rows, self._frames = True, [], []
                self.log.info("recording started")
        elif key == "g":
            self.gripper_closed = not self.gripper_closed
            width = self.cfg.closed_width_m if self.gripper_closed else self.cfg.open_width_m
            self.publish(topics.GRIPPER_COMMAND, m.GripperCommand(
                stamp_ns=self.now_ns(), source=self.name, action="width", width_m=width))
        elif key == "x" and self.recording:
            self.recording, self._rows, self._frames = False, [], []
            self.log.info("recording discarded")

    async def _sample(self, frame: m.CameraFrame, grip: m.GripperState | None,
                      wrench: m.Wrench | None) -> None:
        if len(self._frames) >= self.cfg.max_frames:
            self.log.warning("max_frames reached: stopping the recording")
            self._finish()
            return
        state = await self.arm.read()
        self._frames.append(np.array(frame.image()))
        self._rows.append((
            frame.capture_ns, np.concatenate([state.position, state.quaternion]),
            np.asarray(state.velocity, float),
            grip.opening if grip else np.nan, grip.width_m if grip else np.nan,
            np.array([*wrench.force, *wrench.torque]) if wrench else np.full(6, np.nan)))

    def _finish(self) -> None:
        self.recording = False
        if not self._frames:
            return
        t, pose, vel, opening, width, wr = (np.asarray(c) for c in zip(*self._rows, strict=True))
        dt = np.diff(t) / 1e9
        hz = float(1.0 / np.median(dt)) if dt.size else 10.0
        meta = make_metadata(self.cfg.task, hz, t, pose, vel, opening, width, wr, source="robot")
        out = Path(self.cfg.out_dir)
        index = len(list_demos(out)) if out.exists() else 0
        path = write_demo(out / f"{self.cfg.task}_{index:04d}.npz", Demo(meta, np.stack(self._frames)))
        self.written.append(path)
        self.log.info("wrote %s (%d frames)", path, len(self._frames))
        self._rows, self._frames = [], []


class _QueueInbox:
    """Adapts an asyncio.Queue to the `recv()` that `Select` waits on."""

    def __init__(self, q: asyncio.Queue) -> None:
        self.q = q

    async def recv(self):
        return await self.q.get()
