"""The one schema of every topic payload.

Every message carries `stamp_ns` (monotonic ns when it was made) and `frame_seq`, the sequence
number of the camera frame it derives from (-1 if none), plus `capture_ns` of that frame where
it matters, so end-to-end latency (capture -> arm command) can be read off any message.

Arrays travel as `robotap.arrays.NDArray` (dtype + shape + bytes) and decode without a copy.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import msgspec
import numpy as np

from robotap.arrays import NDArray, pack, unpack
from robotap.motion_plan import StageKind

NonNegInt = Annotated[int, msgspec.Meta(ge=0)]
# A plan stage index (-1: none). The schema bounds it; whether it exists in the plan is the
# consumer's check (it drops and counts messages about stages its plan does not have).
StageIndex = Annotated[int, msgspec.Meta(ge=-1, le=10_000)]
# Free text on the wire (names, reasons): bounded, so a peer cannot make receivers log
# megabytes per message.
Text = Annotated[str, msgspec.Meta(max_length=4000)]
MAX_POINTS = 100_000
MAX_IMAGE_SIDE = 8192


def _vector(value: NDArray, what: str, dtype: str, n: int | None, width: int | None = None
            ) -> np.ndarray:
    """`value` as [n] (width None) or [n, width] of `dtype`, all finite; raises ValueError."""
    if value.dtype != dtype:
        raise ValueError(f"{what} must be {dtype}, got {value.dtype}")
    want = (n,) if width is None else (n, width)
    if len(value.shape) != len(want) or (width is not None and value.shape[1] != width) or (
            n is not None and value.shape[0] != n):
        shape = "[N]" if width is None else f"[N, {width}]"
        raise ValueError(f"{what} must be {shape}"
                         + ("" if n is None else f" with N = {n}") + f", got {list(value.shape)}")
    if value.shape[0] > MAX_POINTS:
        raise ValueError(f"{what}: {value.shape[0]} points, at most {MAX_POINTS}")
    a = unpack(value, what=what)
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ValueError(f"{what} has non-finite values")
    return a


def _check_point_set(points: NDArray, weights: NDArray, ids: NDArray,
                     names: tuple[str, str, str]) -> None:
    """points [N, 2] float32 finite, weights [N] float32 in [0, 1], ids [N] int32."""
    pts = _vector(points, names[0], "float32", None, 2)
    w = _vector(weights, names[1], "float32", len(pts))
    _vector(ids, names[2], "int32", len(pts))
    if ((w < 0) | (w > 1)).any():
        raise ValueError(f"{names[1]} must be in [0, 1]")


def _finite(values, what: str) -> None:
    for x in values:
        if not math.isfinite(x):
            raise ValueError(f"{what} is not finite: {list(values)}")


class Message(msgspec.Struct, frozen=True, kw_only=True):
    """Common header. `source` names the actor that published the message."""

    stamp_ns: int
    frame_seq: int = -1
    source: Text = ""
    # Wall-clock monotonic ns at which the camera frame this message derives from was read.
    # Equal in spirit to capture_ns on a robot; in simulation stamps are simulated time, and
    # this is what end-to-end latency is measured with.
    wall_ns: int = -1


ImageEncoding = Literal["rgb8", "bgr8", "mono8"]
_CHANNELS = {"rgb8": 3, "bgr8": 3, "mono8": 1}


class CameraFrame(Message, frozen=True, kw_only=True):
    """One camera image. `frame_seq` is this frame's own sequence number."""

    capture_ns: int
    height: Annotated[int, msgspec.Meta(ge=1, le=MAX_IMAGE_SIDE)]
    width: Annotated[int, msgspec.Meta(ge=1, le=MAX_IMAGE_SIDE)]
    encoding: ImageEncoding = "rgb8"
    pixels: memoryview

    def __post_init__(self) -> None:
        expected = self.height * self.width * _CHANNELS[self.encoding]
        if self.pixels.nbytes != expected:
            raise ValueError(f"CameraFrame {self.frame_seq}: {self.pixels.nbytes} pixel bytes "
                             f"for {self.height}x{self.width} {self.encoding} (expected {expected})")

    def image(self) -> np.ndarray:
        """[H, W, C] uint8 read-only view on the message buffer."""
        c = _CHANNELS[self.encoding]
        expected = self.height * self.width * c
        if len(self.pixels) != expected:
            raise ValueError(
                f"CameraFrame {self.frame_seq}: {len(self.pixels)} pixel bytes for "
                f"{self.height}x{self.width} {self.encoding} (expected {expected})"
            )
        return np.frombuffer(self.pixels, np.uint8).reshape(self.height, self.width, c)

    @staticmethod
    def from_image(image: np.ndarray, *, frame_seq: int, capture_ns: int, stamp_ns: int,
                   source: str = "", encoding: ImageEncoding = "rgb8") -> CameraFrame:
        """image: [H, W, 3] (or [H, W] for mono8) uint8."""
        img = np.ascontiguousarray(image, dtype=np.uint8)
        return CameraFrame(stamp_ns=stamp_ns, frame_seq=frame_seq, source=source,
                           capture_ns=capture_ns, height=img.shape[0], width=img.shape[1],
                           encoding=encoding, pixels=img.data.cast("B"))


class PointTracks(Message, frozen=True, kw_only=True):
    """Tracker output on one frame.

    points: [N, 2] float32, (x, y) pixels; visibility: [N] float32 in [0, 1];
    point_ids: [N] int32, ids of the points in the active stage's point set.
    """

    capture_ns: int
    stage: StageIndex = -1
    # Wall-clock ns the tracker spent on this frame (so latency can exclude it).
    compute_ns: int = 0
    points: NDArray
    visibility: NDArray
    point_ids: NDArray

    def __post_init__(self) -> None:
        _check_point_set(self.points, self.visibility, self.point_ids,
                         ("PointTracks.points", "PointTracks.visibility", "PointTracks.point_ids"))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pts = unpack(self.points, what="PointTracks.points")
        vis = unpack(self.visibility, what="PointTracks.visibility")
        ids = unpack(self.point_ids, what="PointTracks.point_ids")
        n = pts.shape[0]
        if pts.shape != (n, 2) or vis.shape != (n,) or ids.shape != (n,):
            raise ValueError(f"PointTracks shapes disagree: points {pts.shape}, "
                             f"visibility {vis.shape}, point_ids {ids.shape}")
        return pts, vis, ids

    @staticmethod
    def build(points: np.ndarray, visibility: np.ndarray, point_ids: np.ndarray, *,
              stamp_ns: int, frame_seq: int, capture_ns: int, stage: int = -1,
              source: str = "", compute_ns: int = 0) -> PointTracks:
        """points [N, 2], visibility [N], point_ids [N]. A point a tracker could not place
        (non-finite position or visibility) travels as (0, 0) with visibility 0; visibility
        is clipped to [0, 1]."""
        pts = np.asarray(points, np.float32)
        vis = np.asarray(visibility, np.float32)
        if vis.ndim == 1 and pts.shape == (len(vis), 2):  # else __post_init__ says what is wrong
            lost = ~np.isfinite(vis) | ~np.isfinite(pts).all(axis=-1)
            pts = np.where(lost[:, None], np.float32(0), pts)
            vis = np.where(lost, np.float32(0), np.clip(vis, 0, 1)).astype(np.float32)
        return PointTracks(stamp_ns=stamp_ns, frame_seq=frame_seq, capture_ns=capture_ns,
                           source=source, stage=stage, compute_ns=compute_ns,
                           points=pack(pts), visibility=pack(vis),
                           point_ids=pack(np.asarray(point_ids, np.int32)))


class QuerySelection(Message, frozen=True, kw_only=True):
    """Which plan stage's query set the tracker should run (-1: none). generation: a new value
    for the same stage makes the tracker find its points again from the query features (the
    stage machine's re-acquisition after a stall). queries: "stage", the stage's features, or
    "final", its segment's `final_features` (queried where the demos end; the final phase)."""

    stage: StageIndex
    generation: Annotated[int, msgspec.Meta(ge=0)] = 0
    queries: Literal["stage", "final"] = "stage"


ServoPhase = Literal["select", "follow", "final"]


class ServoTarget(Message, frozen=True, kw_only=True):
    """Where the active points should go. goal: [N, 2] float32 (x, y) pixels;
    weight: [N] float32 visibility of each goal point in the demo; point_ids: [N] int32."""

    stage: StageIndex
    phase: ServoPhase
    demo: int = -1
    demo_frame: int = -1
    goal: NDArray
    weight: NDArray
    point_ids: NDArray

    def __post_init__(self) -> None:
        _check_point_set(self.goal, self.weight, self.point_ids,
                         ("ServoTarget.goal", "ServoTarget.weight", "ServoTarget.point_ids"))


Frame = Literal["camera", "ee", "base"]


class VelocityCommand(Message, frozen=True, kw_only=True):
    """A twist for the arm. 4 DoF: [vx, vy, vz, wz]; 6 DoF: [vx, vy, vz, wx, wy, wz].
    m/s and rad/s in `frame`. `capture_ns` is the capture time of the frame it derives from."""

    twist: Annotated[list[float], msgspec.Meta(min_length=4, max_length=6)]
    frame: Frame = "camera"
    capture_ns: int = -1
    # Tracker compute (wall ns) inside the latency of this command, so it can be excluded.
    compute_ns: int = 0
    # Why the twist is what it is ("servo", "no_points", "clamped", "watchdog: tracks stale"...).
    reason: Text = ""

    def __post_init__(self) -> None:
        if len(self.twist) not in (4, 6):
            raise ValueError(f"VelocityCommand.twist has {len(self.twist)} entries (4 or 6)")
        _finite(self.twist, "VelocityCommand.twist")


GripperAction = Literal["open", "close", "width"]


class GripperCommand(Message, frozen=True, kw_only=True):
    action: GripperAction
    width_m: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.0
    stage: StageIndex = -1


class GripperState(Message, frozen=True, kw_only=True):
    width_m: float
    opening: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
    holding: bool = False
    moving: bool = False


class Wrench(Message, frozen=True, kw_only=True):
    """Force [fx, fy, fz] N and torque [tx, ty, tz] N m in the sensor frame."""

    force: Annotated[list[float], msgspec.Meta(min_length=3, max_length=3)]
    torque: Annotated[list[float], msgspec.Meta(min_length=3, max_length=3)]


class TareRequest(Message, frozen=True, kw_only=True):
    """From the sequencer: zero the force-torque sensor now (after a grasp and its lift, with
    the held object in free air, so its weight is not read as contact force)."""

    stage: StageIndex = -1


class ForcePhase(Message, frozen=True, kw_only=True):
    """From the sequencer: whether a force stage is running and the force it wants (N,
    positive = pressing into the scene along the camera's optical axis)."""

    active: bool
    target_n: Annotated[float, msgspec.Meta(ge=0.0, le=1000.0)] = 0.0
    stage: StageIndex = -1


class ForceCommand(Message, frozen=True, kw_only=True):
    """Force-phase output: while `active`, `vz` replaces the servo's vertical velocity."""

    active: bool
    vz: float = 0.0
    target_n: float = 0.0
    measured_n: float = 0.0
    within_tolerance: bool = False
    stage: StageIndex = -1

    def __post_init__(self) -> None:
        _finite((self.vz, self.target_n), "ForceCommand vz / target_n")


Outcome = Literal["running", "succeeded", "failed", "idle"]
# How a run of the plan ended: "running" when an episode's time ran out first.
PlanOutcome = Literal["succeeded", "failed", "running"]


class StageStatus(Message, frozen=True, kw_only=True):
    stage: StageIndex
    name: Text
    kind: StageKind | Literal[""]  # the plan's tag of the stage; "" once the plan is done
    phase: str = ""
    demo: int = -1
    demo_frame: int = -1
    error_px: float = float("nan")
    threshold_px: float = float("nan")
    outcome: Outcome = "running"
    reason: Text = ""


ActorState = Literal["starting", "running", "stopping", "failed"]


class Heartbeat(Message, frozen=True, kw_only=True):
    """An actor is alive. Sent only while the actor's own code keeps coming back to the
    framework (`robotap.liveness`): a hung actor goes silent. `progress` counts its returns
    from framework waits (it only grows while the actor runs)."""

    actor: Text
    seq: NonNegInt
    state: ActorState = "running"
    period_ns: int = 0
    progress: NonNegInt = 0


class ProtectiveStop(Message, frozen=True, kw_only=True):
    """A software protective stop: the arm stops and stays stopped while `engaged`.
    Releasing (`engaged=False`) is an explicit act, never a timeout."""

    engaged: bool = True
    reason: Text


class RunEvent(Message, frozen=True, kw_only=True):
    """Lifecycle events (episode start/end, actor restarts) for logs and the summary."""

    kind: Text
    detail: Text = ""
