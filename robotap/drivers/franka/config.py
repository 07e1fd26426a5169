"""Config of the Franka driver (`[devices.franka]` in configs/franka_robotiq.toml)."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from robotap.drivers.frames import Extrinsics

Positive = Annotated[float, msgspec.Meta(gt=0)]
Factor = Annotated[float, msgspec.Meta(gt=0, le=1)]
Vec6 = Annotated[list[float], msgspec.Meta(min_length=6, max_length=6)]

# Franka Panda Cartesian limits (Franka "Robot and interface specifications"): the robot
# rejects (reflex) any command beyond these; the driver stays under them by construction.
PANDA_MAX_LINEAR_SPEED = 1.7  # m/s
PANDA_MAX_ANGULAR_SPEED = 2.5  # rad/s


class FrankaConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True,
                   tag_field="driver", tag="franka"):
    """A Franka Panda/FR3 through franky (FCI must be enabled in Desk, brakes open)."""

    # The control box's FCI address (the shop-floor network port, not the arm's base).
    host: str = "172.16.0.2"
    dof: Literal[4, 6] = 4
    # The wrist camera's pose w.r.t. the flange (the protocol's EE frame is the camera's).
    camera: Extrinsics = Extrinsics()
    # Driver-side speed caps (well under the Panda's 1.7 m/s, 2.5 rad/s); a command above
    # them is scaled down uniformly (direction kept) and counted in `clipped`.
    max_linear_speed: Annotated[float, msgspec.Meta(gt=0, le=PANDA_MAX_LINEAR_SPEED)] = 0.15
    max_angular_speed: Annotated[float, msgspec.Meta(gt=0, le=PANDA_MAX_ANGULAR_SPEED)] = 0.6
    # Fraction of the robot's velocity/acceleration/jerk limits franky's trajectory
    # generator (Ruckig) may use: sets how hard a new setpoint or a stop is approached.
    relative_dynamics_factor: Factor = 0.1
    # How long franky holds each velocity setpoint before ramping to rest on its own: a
    # dead-man inside the robot loop. Above the 10 Hz command period with margin for jitter.
    hold_s: Annotated[float, msgspec.Meta(gt=0.05, le=2.0)] = 0.3
    # Impedance mode (the paper): the robot's own Cartesian impedance controller tracks the
    # velocity-integrated setpoint. Stiffness: x, y, z in N/m (10-3000), roll, pitch, yaw in
    # N m/rad (1-300).
    controller: Literal["cartesian_impedance", "joint_impedance"] = "cartesian_impedance"
    cartesian_stiffness: Vec6 = msgspec.field(
        default_factory=lambda: [2000.0, 2000.0, 2000.0, 200.0, 200.0, 200.0])
    # Collision reflex thresholds (franky's defaults are 20 N m and 30 N).
    collision_torque_nm: Positive = 20.0
    collision_force_n: Positive = 30.0
    # "enforce" needs a PREEMPT_RT kernel (docs/hardware.md); "ignore" only for simulators.
    realtime: Literal["enforce", "ignore"] = "enforce"
    # The robot's state clock must advance: frozen this long (wall time) is a lost link.
    state_timeout_s: Annotated[float, msgspec.Meta(gt=0.01, le=5.0)] = 0.3
    # Run libfranka's automatic error recovery at connect (clears a reflex left over from a
    # previous run; never done automatically after a fault during a run).
    recover_on_connect: bool = True
    # Kinesthetic teaching: axes (x, y, z, roll, pitch, yaw) free to move by hand while the
    # pilot's guiding button is held, and whether the elbow is free too.
    teaching_axes: Annotated[list[bool], msgspec.Meta(min_length=6, max_length=6)] = \
        msgspec.field(default_factory=lambda: [True] * 6)
    teaching_elbow: bool = True

    def __post_init__(self) -> None:
        k = self.cartesian_stiffness
        if not all(10.0 <= x <= 3000.0 for x in k[:3]) or not all(1.0 <= x <= 300.0 for x in k[3:]):
            raise ValueError(f"cartesian_stiffness {k}: translation in [10, 3000] N/m, rotation "
                             f"in [1, 300] N m/rad (libfranka's ranges)")
