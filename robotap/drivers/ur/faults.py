"""UR safety modes and ur-rtde errors -> `ArmFault`. Pure, tested without a robot.

Safety mode codes are the controller's (RTDE output `safety_mode`, URScript
get_safety_mode): 1 normal and 2 reduced allow motion; everything else stops the arm.
"""

from __future__ import annotations

from robotap.drivers.errors import ArmFault

# code -> (name, kind, recoverable once released, what to do)
SAFETY_MODES: dict[int, tuple[str, str, bool, str]] = {
    3: ("protective stop", "reflex", True,
        "collision or safety limit; unlock the protective stop on the pendant"),
    4: ("recovery mode", "limit", True, "a joint is outside its safety limits: jog it back"),
    5: ("safeguard stop", "robot_mode", True, "a safeguard input is open (light curtain, door)"),
    6: ("system emergency stop", "robot_mode", False, "release the system e-stop, restart"),
    7: ("robot emergency stop", "robot_mode", False, "release the e-stop button, restart"),
    8: ("safety violation", "limit", False, "check the safety configuration, restart"),
    9: ("safety fault", "robot_mode", False, "see the pendant's log, restart the controller"),
    10: ("validate joint id", "robot_mode", False, "confirm joint ids on the pendant"),
    11: ("undefined safety mode", "unknown", False, "restart the controller"),
    12: ("automatic mode safeguard stop", "robot_mode", True, "a safeguard input is open"),
    13: ("three-position enabling stop", "robot_mode", True, "hold the enabling device"),
}
MOTION_ALLOWED = (1, 2)


def safety_fault(mode: int, device: str) -> ArmFault | None:
    """None when `mode` allows motion, else the fault naming the mode."""
    if mode in MOTION_ALLOWED:
        return None
    name, kind, recoverable, hint = SAFETY_MODES.get(
        mode, (f"safety mode {mode}", "unknown", False, "see the pendant"))
    return ArmFault(device, f"{name} (safety mode {mode}): {hint}", kind, recoverable)


def ur_fault(error: BaseException, device: str) -> ArmFault:
    """ur-rtde raises RuntimeError for a lost/refused connection and a dead control script."""
    if isinstance(error, ArmFault):
        return error if error.device == device else ArmFault(device, error.reason, error.kind,
                                                             error.recoverable)
    text = str(error) or type(error).__name__
    if isinstance(error, RuntimeError | ConnectionError | OSError):
        return ArmFault(device, f"RTDE link: {text} (robot on? Remote Control mode? network?)",
                        "connection", False)
    return ArmFault(device, f"{type(error).__name__}: {text}", "unknown", False)
