"""A robot state that stopped advancing (shared by the Franka and UR arms)."""

from __future__ import annotations


class FrozenStateWatch:
    """Detects a robot state that stopped advancing: the robot's state carries its own
    clock (ms: libfranka's time, RTDE's timestamp); if it does not move for `timeout_s` of wall time, the link is down even
    when no call fails (seen with franky: a link lost just as a motion starts leaves every
    later call returning normally, on the last state, for as long as one keeps calling)."""

    def __init__(self, timeout_s: float) -> None:
        self.timeout_s = timeout_s
        self._robot_ms: int | None = None
        self._changed_at = 0.0

    def frozen_for(self, robot_ms: int, now_s: float) -> float | None:
        """Seconds the robot clock has been stuck, if beyond `timeout_s`; else None."""
        if robot_ms != self._robot_ms:
            self._robot_ms = robot_ms
            self._changed_at = now_s
            return None
        stuck = now_s - self._changed_at
        return stuck if stuck > self.timeout_s else None
