"""What a hardware driver raises when the device, not the caller, is at fault.

Every class carries `device` (what it is and where: ``"robotiq-2f85 at /dev/ttyUSB0"``) and
`reason` (one line a person can act on). Bad arguments and bad configs stay `ValueError`.

    DriverError                   base; catch this to catch any device problem
    +-- DeviceTimeout             no (valid) answer within the configured timeout
    +-- DeviceDisconnected        the port/link went away (unplugged, closed, EIO)
    +-- DeviceFault               the device reports a fault of its own (`code`, `hint`)
    |   +-- GripperFault          Robotiq gFLT codes (robotap.drivers.robotiq.gripper)
    +-- CameraStalled             a camera delivered no new frame within its timeout
    +-- ArmFault                  the arm stopped itself or refuses motion: a reflex
                                  (collision, joint/cartesian limit), a communication
                                  constraint violation, a lost connection, a protective stop

`ArmFault` is the one the runtime must turn into a protective stop: a driver's
`command_velocity()` / `stop()` / `read()` raises it as soon as the binding reports the
error, and `protective_stop(fault, source)` gives the `robotap.messages.ProtectiveStop` to
publish on `robotap.topics.PROTECTIVE_STOP` (the arm actor latches it; releasing it is an
explicit act after the operator has looked at the robot, never automatic).
"""

from __future__ import annotations

from robotap import messages as m


class DriverError(Exception):
    """A device problem. `device`: which device and where; `reason`: what happened."""

    def __init__(self, device: str, reason: str) -> None:
        super().__init__(f"{device}: {reason}")
        self.device = device
        self.reason = reason


class DeviceTimeout(DriverError):
    """The device did not answer (or answered garbage) within `timeout_s`."""

    def __init__(self, device: str, reason: str, timeout_s: float) -> None:
        super().__init__(device, f"{reason} (no valid answer within {timeout_s:g} s)")
        self.timeout_s = timeout_s


class DeviceDisconnected(DriverError):
    """The link to the device is gone (port closed, unplugged, I/O error)."""


class DeviceFault(DriverError):
    """The device reports a fault. `code`: its own fault code; `hint`: what to do."""

    def __init__(self, device: str, reason: str, code: int, hint: str = "") -> None:
        text = f"{reason} (fault 0x{code:02X})" + (f"; {hint}" if hint else "")
        super().__init__(device, text)
        self.code = code
        self.hint = hint


class GripperFault(DeviceFault):
    """A gripper fault code. `needs_reset`: only a re-activation clears it."""

    def __init__(self, device: str, reason: str, code: int, hint: str = "",
                 needs_reset: bool = False) -> None:
        super().__init__(device, reason, code, hint)
        self.needs_reset = needs_reset


class CameraStalled(DriverError):
    """No new frame for longer than the camera's `frame_timeout_s`."""


class ArmFault(DriverError):
    """The arm cannot (or must not) follow commands: the runtime engages a protective stop.

    `kind`: a short machine-readable class of the error ("reflex", "communication",
    "limit", "connection", "robot_mode", "unknown"); `recoverable`: whether the binding's
    automatic error recovery may clear it once the stop is released (a reflex usually is;
    a lost connection is not)."""

    def __init__(self, device: str, reason: str, kind: str = "unknown",
                 recoverable: bool = False) -> None:
        super().__init__(device, reason)
        self.kind = kind
        self.recoverable = recoverable


def protective_stop(fault: DriverError, source: str, stamp_ns: int) -> m.ProtectiveStop:
    """The protective-stop message for a driver fault (engaged, reason = the fault's text)."""
    return m.ProtectiveStop(stamp_ns=stamp_ns, source=source, engaged=True, reason=str(fault))
