"""Shared pieces of the actor tests: a tiny plan, a scripted tracker, fake drivers."""

from __future__ import annotations

import asyncio

import numpy as np

from robotap.arrays import pack
from robotap.drivers.protocols import Frame
from robotap.motion_plan import GripperStage, MotionPlan, ServoStage, make_servo_segment
from robotap.tracking.protocol import QueryFeatures

MS = 1_000_000
H, W = 120, 160


def grid(n: int = 16, cx: float = 80, cy: float = 60, r: float = 30) -> np.ndarray:
    k = int(np.sqrt(n))
    xs, ys = np.meshgrid(np.linspace(cx - r, cx + r, k), np.linspace(cy - r, cy + r, k))
    return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float32)


def features(n: int, backend: str = "scripted", fingerprint: str = "fp-1") -> QueryFeatures:
    return QueryFeatures(backend, fingerprint, n, {"xy": pack(grid(n))})


def plan(goal: np.ndarray | None = None, with_gripper: bool = True) -> MotionPlan:
    goal = grid() if goal is None else goal
    n = len(goal)
    tracks = np.stack([goal, goal])[None]  # [D=1, T=2, N, 2]
    seg = make_servo_segment(features(n), tracks, np.ones((1, 2, n), np.float32), (H, W),
                             point_ids=np.arange(100, 100 + n))
    stages = [ServoStage(name="reach", segment=seg)]
    if with_gripper:
        stages.append(GripperStage(name="grasp", action="close", target_width_m=0.02))
    return MotionPlan(task_name="test", tracker_backend="scripted", tracker_fingerprint="fp-1",
                      stages=stages)


class ScriptedTracker:
    """Returns the query grid shifted by `offset` (what a perfect tracker would see)."""

    name = "scripted"

    def __init__(self) -> None:
        self.offset = np.zeros(2, np.float32)
        self.set_calls = 0
        self.n = 0

    def fingerprint(self) -> str:
        return "fp-1"

    def query_features(self, frames, queries):
        raise NotImplementedError

    def set_queries(self, f: QueryFeatures) -> None:
        self.set_calls += 1
        self.n = f.count

    def step(self, frame):
        return grid(self.n) + self.offset, np.ones(self.n, np.float32)


class FakeCamera:
    width, height = W, H

    def __init__(self, clock) -> None:
        self.clock = clock
        self.reads = 0

    async def read(self) -> Frame:
        self.reads += 1
        img = np.full((H, W, 3), self.reads % 255, np.uint8)
        return Frame(img, self.clock.now_ns())


class FakeGripper:
    max_width = 0.085

    def __init__(self) -> None:
        self._width = 0.085
        self.target = 0.085

    async def set_width(self, width: float) -> None:
        self.target = width

    async def open(self) -> None:
        self.target = self.max_width

    async def close(self) -> None:
        self.target = 0.0

    async def width(self) -> float:
        # Moves 5 mm per read towards the target.
        self._width += float(np.clip(self.target - self._width, -0.005, 0.005))
        return self._width

    async def opening(self) -> float:
        return self._width / self.max_width

    async def is_holding(self) -> bool:
        return False


async def start(actor):
    task = asyncio.create_task(actor.run())
    await asyncio.sleep(0)
    return task


async def stop(task) -> None:
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
