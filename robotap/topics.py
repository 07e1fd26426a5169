"""Topic names, their payload types and delivery policy: the dataflow in one table.

A key is relative; the bus prefixes it with the run's namespace (`robotap/<robot>/...`), so two
robots on one zenoh network never hear each other.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic, Literal, TypeVar

from robotap import messages as m

T = TypeVar("T")

Delivery = Literal["latest", "queue"]


@dataclass(frozen=True)
class Topic(Generic[T]):
    """key: relative key expression; type: the msgspec Struct of its payload;
    delivery: `latest` (sensors: a slow reader sees only the newest sample) or `queue`
    (events: every sample, bounded; overflow drops the oldest and is counted)."""

    key: str
    type: type[T]
    delivery: Delivery = "latest"
    depth: int = 1

    def __post_init__(self) -> None:
        if not self.key or self.key.startswith("/") or self.key.endswith("/"):
            raise ValueError(f"topic key {self.key!r} must be relative and non-empty")
        if any(c in self.key for c in "*$?#"):
            raise ValueError(f"topic key {self.key!r} must not contain wildcards")
        if self.depth < 1:
            raise ValueError(f"topic {self.key}: depth must be >= 1")


CAMERA_FRAME = Topic("camera/frame", m.CameraFrame)
TRACKS = Topic("tracker/tracks", m.PointTracks)
SERVO_TARGET = Topic("sequencer/target", m.ServoTarget)
TRACKER_QUERY = Topic("sequencer/query", m.QuerySelection)
STAGE_STATUS = Topic("sequencer/status", m.StageStatus, "queue", 64)
SERVO_COMMAND = Topic("servo/command", m.VelocityCommand)
FORCE_PHASE = Topic("sequencer/force_phase", m.ForcePhase)
# Open-loop twists of the plan (constant-motion stages, holding still during gripper stages).
MOTION_COMMAND = Topic("sequencer/motion", m.VelocityCommand)
FORCE_COMMAND = Topic("force/command", m.ForceCommand)
ARM_COMMAND = Topic("arm/command", m.VelocityCommand)
GRIPPER_COMMAND = Topic("gripper/command", m.GripperCommand, "queue", 16)
GRIPPER_STATE = Topic("gripper/state", m.GripperState)
WRENCH = Topic("ft/wrench", m.Wrench)
FT_TARE = Topic("ft/tare", m.TareRequest, "queue", 4)
HEARTBEAT = Topic("health/heartbeat", m.Heartbeat, "queue", 256)
PROTECTIVE_STOP = Topic("safety/stop", m.ProtectiveStop, "queue", 16)
EVENTS = Topic("run/events", m.RunEvent, "queue", 64)

ALL: tuple[Topic, ...] = (
    CAMERA_FRAME, TRACKS, SERVO_TARGET, TRACKER_QUERY, STAGE_STATUS, SERVO_COMMAND, FORCE_PHASE,
    MOTION_COMMAND, FORCE_COMMAND,
    ARM_COMMAND, GRIPPER_COMMAND, GRIPPER_STATE, WRENCH, FT_TARE, HEARTBEAT, PROTECTIVE_STOP,
    EVENTS,
)
