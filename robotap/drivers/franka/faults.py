"""Franka errors -> `ArmFault`: the mapping from what libfranka/franky raise to the reason a
person reads in the protective stop. Pure (matches on class names and libfranka's error
names), so it is tested without the binding or a robot.

libfranka reports a failed motion as a ControlException whose message lists the error flags
that were set (franka::Errors, e.g. "cartesian_reflex"); a lost link as NetworkException;
a refused command (robot in Reflex/User-stop mode, wrong mode) as CommandException.
"""

from __future__ import annotations

import re

from robotap.drivers.errors import ArmFault

# franka::Errors flag -> (kind, what a person should know).
ERRORS: dict[str, tuple[str, str]] = {
    "communication_constraints_violation": (
        "communication", "the 1 kHz loop missed its deadline (real-time kernel? cable? "
        "CPU load on the control PC?)"),
    "cartesian_reflex": ("reflex", "collision: Cartesian force threshold exceeded"),
    "joint_reflex": ("reflex", "collision: joint torque threshold exceeded"),
    "self_collision_avoidance_violation": ("reflex", "the arm would collide with itself"),
    "power_limit_violation": ("reflex", "power limit exceeded"),
    "instability_detected": ("reflex", "controller instability detected"),
    "tau_j_range_violation": ("reflex", "joint torque out of range"),
    "force_control_safety_violation": ("reflex", "force control safety violation"),
    "max_goal_pose_deviation_violation": ("reflex", "too far from the goal pose"),
    "max_path_pose_deviation_violation": ("reflex", "too far from the commanded path"),
    "cartesian_velocity_profile_safety_violation": (
        "reflex", "Cartesian velocity profile safety violation"),
    "joint_position_limits_violation": ("limit", "a joint reached its position limit"),
    "joint_velocity_violation": ("limit", "joint velocity limit exceeded"),
    "cartesian_position_limits_violation": ("limit", "Cartesian position limit reached"),
    "cartesian_velocity_violation": ("limit", "Cartesian velocity limit exceeded"),
    "cartesian_motion_generator_velocity_limits_violation": (
        "limit", "commanded Cartesian velocity beyond the robot's limits"),
    "cartesian_motion_generator_joint_position_limits_violation": (
        "limit", "the commanded motion drives a joint into its position limit"),
    "cartesian_motion_generator_joint_velocity_limits_violation": (
        "limit", "the commanded motion needs a joint velocity beyond its limit (singularity?)"),
    "cartesian_motion_generator_elbow_limit_violation": ("limit", "elbow limit reached"),
    "cartesian_motion_generator_velocity_discontinuity": (
        "limit", "commanded Cartesian velocity jumped (acceleration limit)"),
    "cartesian_motion_generator_acceleration_discontinuity": (
        "limit", "commanded Cartesian acceleration jumped (jerk limit)"),
    "cartesian_motion_generator_joint_velocity_discontinuity": (
        "limit", "commanded motion makes a joint velocity jump"),
    "cartesian_motion_generator_joint_acceleration_discontinuity": (
        "limit", "commanded motion makes a joint acceleration jump"),
}
_RECOVERABLE_KINDS = {"reflex", "limit", "communication", "robot_mode"}
_FLAG = re.compile(r"[a-z]+(?:_[a-z0-9]+)+")


def error_flags(text: str) -> list[str]:
    """The franka::Errors names mentioned in `text`, in order, without duplicates."""
    seen: list[str] = []
    for word in _FLAG.findall(text):
        if (word in ERRORS or word.endswith(("_violation", "_reflex", "_discontinuity"))) \
                and word not in seen:
            seen.append(word)
    return seen


def arm_fault(error: BaseException, device: str) -> ArmFault:
    """The `ArmFault` for anything franky/libfranka raised (already an ArmFault: unchanged)."""
    if isinstance(error, ArmFault):
        return error if error.device == device else ArmFault(device, error.reason, error.kind,
                                                             error.recoverable)
    name = type(error).__name__
    text = str(error).strip() or name
    flags = error_flags(text)
    if flags:
        kind = ERRORS.get(flags[0], ("reflex", ""))[0]
        details = "; ".join(f"{f}: {ERRORS[f][1]}" if f in ERRORS else f for f in flags)
        return ArmFault(device, f"{name}: {details}", kind, kind in _RECOVERABLE_KINDS)
    if name == "NetworkException":
        return ArmFault(device, f"connection to the robot failed ({text}); check the FCI cable, "
                        f"the address, and that FCI is enabled in Desk", "connection", False)
    if name in ("ProtocolException", "IncompatibleVersionException"):
        return ArmFault(device, f"{name}: {text} (libfranka and robot firmware disagree: "
                        f"check the franky/libfranka version for this system image)",
                        "connection", False)
    if name == "RealtimeException":
        return ArmFault(device, f"{name}: {text} (run on a PREEMPT_RT kernel with rtprio, "
                        f"see docs/hardware.md)", "communication", False)
    lowered = text.lower()
    if name in ("CommandException", "InvalidOperationException") or "mode" in lowered:
        if "reflex" in lowered:
            return ArmFault(device, f"{name}: robot in Reflex mode ({text})", "reflex", True)
        return ArmFault(device, f"{name}: {text} (robot not ready: brakes, user stop, Desk "
                        f"mode?)", "robot_mode", True)
    if name == "ControlException":
        return ArmFault(device, f"{name}: {text}", "reflex", True)
    return ArmFault(device, f"{name}: {text}", "unknown", False)

