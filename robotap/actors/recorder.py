"""The recorder actor: records kinesthetic demos on the real robot path, as in the paper
("we move the robot via the Franka cuff ... we used a keyboard to open and close the gripper").

At every camera frame while recording it samples the arm state (`Arm.read()`), the newest
gripper state and wrench, and keeps them with the frame; single keys (a terminal in raw
mode: no Enter; any `keys` async iterator in tests) drive it:

    r  start / stop a recording (stop writes the demo)     g  toggle the gripper
    x  discard the current recording                       q  quit

While a recording runs the arm is in its teaching mode (`TeachableArm.set_teaching`: the
Franka's guiding mode, the UR's freedrive), so the person moves it by hand; it leaves
teaching mode when the recording stops, is discarded, or the recorder ends. A state line
(`display`) says what is going on. Demos are written in robotap's demo format
(`robotap/demo_format.py`, atomic), the same files the simulated recorder writes, as
`<out_dir>/<task>_<NNNN>.npz`, on a worker thread: the camera keeps being read meanwhile.
"""

from __future__ import annotations

import asyncio
import contextlib
import sys
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import msgspec
import numpy as np

from robotap import messages as m
from robotap import topics
from robotap.actors.base import Actor, ActorContext, Select
from robotap.demo_format import Demo, list_demos, make_metadata, write_demo
from robotap.drivers.protocols import Arm, TeachableArm


class RecorderConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The `[recorder]` table."""

    out_dir: str = "demos/real"
    task: str = "task"
    # Gripper widths (m) the `g` key toggles between.
    open_width_m: float = 0.085
    closed_width_m: float = 0.0
    max_frames: int = 6000


async def terminal_keys() -> AsyncIterator[str]:
    """Keys typed on stdin: on a terminal one at a time as pressed (cbreak mode, restored at
    the end); otherwise (a pipe, a script) the characters of each line."""
    loop = asyncio.get_running_loop()
    if not sys.stdin.isatty():
        while True:
            line = await loop.run_in_executor(None, sys.stdin.readline)
            if not line:
                return
            for ch in line.strip():
                yield ch
    import termios
    import tty

    fd = sys.stdin.fileno()
    saved = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)
        while True:
            ch = await loop.run_in_executor(None, sys.stdin.read, 1)
            if not ch:
                return
            yield ch
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


def print_state(line: str) -> None:
    """The recorder's state line: rewritten in place on a terminal, one line each otherwise."""
    if sys.stdout.isatty():
        sys.stdout.write("\r\x1b[2K" + line)
    else:
        sys.stdout.write(line + "\n")
    sys.stdout.flush()


class RecorderActor(Actor):
    inputs = (topics.CAMERA_FRAME, topics.GRIPPER_STATE, topics.WRENCH)
    outputs = (topics.GRIPPER_COMMAND,)

    def __init__(self, name: str, ctx: ActorContext, arm: Arm, cfg: RecorderConfig,
                 keys: AsyncIterator[str] | None = None,
                 display: Callable[[str], None] | None = print_state) -> None:
        super().__init__(name, ctx)
        self.arm = arm
        self.cfg = cfg
        self.keys = keys
        self.display = display
        self.recording = False
        self.teaching = False
        self.gripper_closed = False
        self.written: list[Path] = []
        self._rows: list[tuple] = []
        self._frames: list[np.ndarray] = []
        self._shown_at = -1  # frame count at the last state line while recording
        self._missing: list[str] = []  # device states the last sample had no value of
        self._last_line = ""
        self._index = 0  # the number of the demo being recorded

    async def run(self) -> None:
        gripper = self.subscribe(topics.GRIPPER_STATE)
        wrench = self.subscribe(topics.WRENCH)
        frames = self.subscribe(topics.CAMERA_FRAME)
        keys = self.keys if self.keys is not None else terminal_keys()
        key_queue: asyncio.Queue[str | None] = asyncio.Queue()

        async def pump() -> None:
            # Whatever ends the keys (the terminal closed, its reader failed), the recorder
            # hears of it as "quit" and saves the demo under way: never a silent hang.
            try:
                async for k in keys:
                    await key_queue.put(k)
            except Exception:
                self.log.exception("reading keys failed: stopping as on q")
            finally:
                key_queue.put_nowait(None)

        pump_task = asyncio.create_task(pump())
        sel = Select(self.clock, frame=frames, key=_QueueInbox(key_queue))
        self.log.info("recorder ready: r = start/stop, g = gripper, x = discard, q = quit")
        self._show()
        try:
            while True:
                got = await sel.wait()
                if "frame" in got and self.recording:
                    await self._sample(got["frame"], gripper.latest(), wrench.latest())
                if "key" in got:
                    key = got["key"]
                    if key is None or key == "q":
                        if self.recording:
                            await self._finish()
                        return
                    await self._on_key(key)
        finally:
            sel.close()
            pump_task.cancel()
            # Never leave the arm limp: teaching off whatever ended the recorder.
            if self.teaching:
                with contextlib.suppress(Exception):
                    await self._set_teaching(False)
            if self.display is not None:
                self.display(f"recorder done: {len(self.written)} demos written")

    async def _on_key(self, key: str) -> None:
        if key == "r":
            if self.recording:
                await self._finish()
            else:
                await self._set_teaching(True)
                self._index = self._next_index()  # one folder listing per demo, not per line
                self.recording, self._rows, self._frames = True, [], []
                self._shown_at = -1
                self.log.info("recording started")
        elif key == "g":
            self.gripper_closed = not self.gripper_closed
            width = self.cfg.closed_width_m if self.gripper_closed else self.cfg.open_width_m
            self.publish(topics.GRIPPER_COMMAND, m.GripperCommand(
                stamp_ns=self.now_ns(), source=self.name, action="width", width_m=width))
        elif key == "x" and self.recording:
            self.recording, self._rows, self._frames = False, [], []
            await self._set_teaching(False)
            self.log.info("recording discarded")
        self._show()

    async def _set_teaching(self, enabled: bool) -> None:
        if isinstance(self.arm, TeachableArm):
            await self.arm.set_teaching(enabled)
        elif enabled:
            self.log.warning("the arm has no teaching mode: move it by its own means")
        self.teaching = enabled

    def _show(self) -> None:
        if self.display is None:
            return
        grip = "closed" if self.gripper_closed else "open"
        if self.recording:
            n = len(self._frames)
            seconds = (self._rows[-1][0] - self._rows[0][0]) / 1e9 if len(self._rows) > 1 else 0.0
            line = (f"REC {self.cfg.task} demo {self._index}: {n} frames, {seconds:.1f} s, "
                    f"gripper {grip}, teaching {'on' if self.teaching else 'off'} | "
                    "r stop + save, x discard, g gripper")
            if self._missing:
                line += f" | no {' or '.join(self._missing)} state yet (recorded as NaN)"
        else:
            line = (f"ready: {len(self.written)} demos written to {self.cfg.out_dir}, gripper "
                    f"{grip} | r record, g gripper, q quit")
        if line != self._last_line:
            self._last_line = line
            self.display(line)

    def _next_index(self) -> int:
        out = Path(self.cfg.out_dir)
        return len(list_demos(out)) if out.exists() else 0

    async def _sample(self, frame: m.CameraFrame, grip: m.GripperState | None,
                      wrench: m.Wrench | None) -> None:
        if len(self._frames) >= self.cfg.max_frames:
            self.log.warning("max_frames reached: stopping the recording")
            await self._finish()
            return
        state = await self.arm.read()
        # Recorded as NaN, and said on the state line: a demo without the gripper's state
        # cannot be cut into stages (wait for the devices before pressing r).
        self._missing = [name for name, v in (("gripper", grip), ("F/T", wrench)) if v is None]
        self._frames.append(np.array(frame.image()))
        self._rows.append((
            frame.capture_ns, np.concatenate([state.position, state.quaternion]),
            np.asarray(state.velocity, float),
            grip.opening if grip else np.nan, grip.width_m if grip else np.nan,
            np.array([*wrench.force, *wrench.torque]) if wrench else np.full(6, np.nan)))
        if len(self._frames) - self._shown_at >= 10:  # about a line a second at 10 Hz
            self._shown_at = len(self._frames)
            self._show()

    async def _finish(self) -> None:
        self.recording = False
        await self._set_teaching(False)
        rows, frames, self._rows, self._frames = self._rows, self._frames, [], []
        if not frames:
            self._show()
            return
        t, pose, vel, opening, width, wr = (np.asarray(c) for c in zip(*rows, strict=True))
        dt = np.diff(t) / 1e9
        hz = float(1.0 / np.median(dt)) if dt.size else 10.0
        meta = make_metadata(self.cfg.task, hz, t, pose, vel, opening, width, wr, source="robot")
        path = Path(self.cfg.out_dir) / f"{self.cfg.task}_{self._index:04d}.npz"
        if self.display is not None:
            self.display(f"writing {path} ({len(frames)} frames) ...")
        # Compressing minutes of frames takes seconds: off the event loop, so the camera and
        # the other actors on this loop keep running.
        await asyncio.to_thread(write_demo, path, Demo(meta, np.stack(frames)))
        self.written.append(path)
        self.log.info("wrote %s (%d frames)", path, len(frames))
        self._show()


class _QueueInbox:
    """Adapts an asyncio.Queue to the `recv()` that `Select` waits on."""

    def __init__(self, q: asyncio.Queue) -> None:
        self.q = q

    async def recv(self):
        return await self.q.get()
