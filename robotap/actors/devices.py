"""Sensor and gripper actors: each owns one driver and turns it into a topic.

- `CameraActor`: `Camera.read()` at `fps`, publishes frames (latest-wins); a read that returns
  the same capture as before is a dropped frame and is counted.
- `GripperActor`: executes gripper commands in order; publishes the gripper state at `rate_hz`.
- `ForceTorqueActor`: publishes the wrench at `rate_hz`; tares the sensor at start.
"""

from __future__ import annotations

import asyncio
import time
from typing import Annotated

import msgspec

from robotap import messages as m
from robotap import topics
from robotap.actors.base import Actor, ActorContext
from robotap.drivers.protocols import Camera, ForceTorque, Gripper

_Hz = Annotated[float, msgspec.Meta(gt=0, le=1000)]


class CameraActorConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    fps: _Hz = 10.0


class CameraActor(Actor):
    outputs = (topics.CAMERA_FRAME,)

    def __init__(self, name: str, ctx: ActorContext, camera: Camera, cfg: CameraActorConfig) -> None:
        super().__init__(name, ctx)
        self.camera = camera
        self.cfg = cfg
        self.seq = 0
        self.dropped = 0
        self._last_capture = -1

    async def run(self) -> None:
        async for _ in self.ticks(int(1e9 / self.cfg.fps)):
            frame = await self.camera.read()
            if frame.t_ns == self._last_capture:
                self.dropped += 1
                continue
            self._last_capture = frame.t_ns
            msg = m.CameraFrame.from_image(frame.image, frame_seq=self.seq, capture_ns=frame.t_ns,
                                           stamp_ns=self.now_ns(), source=self.name)
            self.publish(topics.CAMERA_FRAME, msgspec.structs.replace(msg, wall_ns=time.monotonic_ns()))
            self.seq += 1

    def stats(self) -> dict[str, int]:
        return {"frames": self.seq, "dropped": self.dropped,
                "late_ticks": self.tick_stats.overruns}


class GripperActorConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    rate_hz: _Hz = 10.0


class GripperActor(Actor):
    inputs = (topics.GRIPPER_COMMAND,)
    outputs = (topics.GRIPPER_STATE,)

    def __init__(self, name: str, ctx: ActorContext, gripper: Gripper, cfg: GripperActorConfig) -> None:
        super().__init__(name, ctx)
        self.gripper = gripper
        self.cfg = cfg
        self.commands = 0
        self._last_width: float | None = None

    async def run(self) -> None:
        commands = self.subscribe(topics.GRIPPER_COMMAND)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._execute(commands))
            tg.create_task(self._report())

    async def _execute(self, commands) -> None:
        async for cmd in commands:
            if cmd.action == "open":
                await self.gripper.open()
            elif cmd.action == "close":
                await self.gripper.close()
            else:
                await self.gripper.set_width(cmd.width_m)
            self.commands += 1

    async def _report(self) -> None:
        async for _ in self.ticks(int(1e9 / self.cfg.rate_hz)):
            width = await self.gripper.width()
            moving = self._last_width is not None and abs(width - self._last_width) > 2e-4
            self._last_width = width
            self.publish(topics.GRIPPER_STATE, m.GripperState(
                stamp_ns=self.now_ns(), source=self.name, width_m=width,
                opening=min(max(await self.gripper.opening(), 0.0), 1.0),
                holding=await self.gripper.is_holding(), moving=moving))


class ForceTorqueActorConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    rate_hz: _Hz = 50.0
    zero_at_start: bool = True


class ForceTorqueActor(Actor):
    """Publishes the wrench at `rate_hz`; zeroes the sensor at start and whenever the
    sequencer asks (`FT_TARE`: after a grasp, so a held tool's weight is not contact force)."""

    inputs = (topics.FT_TARE,)
    outputs = (topics.WRENCH,)

    def __init__(self, name: str, ctx: ActorContext, sensor: ForceTorque,
                 cfg: ForceTorqueActorConfig) -> None:
        super().__init__(name, ctx)
        self.sensor = sensor
        self.cfg = cfg
        self.tares = 0

    async def run(self) -> None:
        tares = self.subscribe(topics.FT_TARE)
        if self.cfg.zero_at_start:
            await self.sensor.zero()
        async for _ in self.ticks(int(1e9 / self.cfg.rate_hz)):
            if tares.poll() is not None:
                while tares.poll() is not None:
                    pass
                await self.sensor.zero()
                self.tares += 1
                self.log.info("force-torque sensor tared (request %d)", self.tares)
            wrench, t_ns = await self.sensor.read()
            self.publish(topics.WRENCH, m.Wrench(
                stamp_ns=t_ns, source=self.name, force=[float(x) for x in wrench[:3]],
                torque=[float(x) for x in wrench[3:6]]))
