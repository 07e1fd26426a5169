"""The `[sim]` configuration section: which task, which seed, camera, rendering and physics.

Self-contained so the runtime config can embed it as one table. Example (`configs/sim_pick_place.toml`):

    [sim]
    task = "pick_place"
    seed = 0
    camera_width = 640
    camera_height = 480
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Literal

import msgspec

TaskName = Literal["pick_place", "stack", "insert", "press_slide"]
# Seconds (a fixed, reproducible latency) or "measured" (the tracker's own compute time).
PerceptionLatency = Annotated[float, msgspec.Meta(ge=0.0, le=5.0)] | Literal["measured"]
# The simulated Panda's collision reflex unless `sim.collision_force_n` says otherwise: the
# force threshold the Franka driver gives the real arm (drivers/franka/config.py; a test holds
# the two equal).
PANDA_COLLISION_FORCE_N = 30.0


class SimConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """Simulator settings.

    task: which task to build.
    robot: "gantry" (a 4-DoF x, y, z, yaw wrist, exact and fast: the default) or "panda" (a
        Franka Panda under Cartesian impedance torque control, robotap/sim/panda.py; needs
        `robotap-sim assets` once). Both carry the same gripper, F/T sensor and camera.
    teaching: how the scripted demonstrator moves an arm that has a guiding mode (the Panda):
        "hand" pushes its cuff with the arm in guiding mode, as kinesthetic teaching does;
        "setpoint" commands the impedance controller as a robot moving itself. The gantry
        has no guiding mode: its demos are the setpoint's either way.
    teaching_axes: the axes (x, y, z, roll, pitch, yaw) the Panda's guiding mode frees for the
        hand, as `[devices.franka] teaching_axes` on the real arm; the others stay under
        impedance. Default: roll and pitch held, as a 4-DoF plan cannot reproduce them (a
        demo taught with the camera tilted by hand shows views the servo cannot reach).
    seed: first episode seed; demo `i` of a recording uses `seed + i`.
    camera_width, camera_height: wrist camera image size in pixels.
    camera_fovy_deg: vertical field of view of the wrist camera.
    shadows: render shadows (costs 60-150 ms a frame on CPU).
    multisamples: MSAA samples (0 = off; also costly on CPU).
    timestep: physics step in seconds.
    control_hz: rate of the end-effector velocity interface (the paper's 10 Hz).
    ft_noise_n: standard deviation of white noise on each force reading, N (torques get
        1/100 of it, in N m); 0 = exact. A Robotiq FT 300 is about 0.1 N.
    perception_latency_s: simulated seconds from a frame's capture to its tracks reaching the
        sequencer and servo, while the physics moves on and the arm keeps executing the
        previous command (as on a robot whose tracker takes that long). The tracker is busy
        meanwhile: it takes the newest frame when it is done, so a latency above the control
        period also lowers the tracking rate. A number keeps runs deterministic; "measured"
        charges each step's actual compute time on this machine (realistic, not
        reproducible). 0 = the tracker is instantaneous (frozen physics while it computes).
    arm_driver: what moves the arm in runtime episodes: "sim" (`drivers/sim.SimArm`, the
        simulator's wrist interface) or "franka" (the real `drivers/franka.FrankaArm` on
        `drivers/sim/franka_backend.SimPandaBackend`: its twist expansion, speed caps,
        camera-to-tool conversion, dead-man hold and fault mapping run as on the robot;
        `robot = "panda"` only). The scripted demonstrator moves the arm itself either way.
    collision_force_n: the simulated Panda's Cartesian collision reflex, N: in a runtime
        episode, an external force at the flange (the F/T sensor's, tared with the empty
        gripper) above this on any axis stops the arm with a protective stop naming
        `cartesian_reflex`, as the real arm does above its collision threshold. Unset (the
        default): the robot's own, `PANDA_COLLISION_FORCE_N` (30 N, what the Franka driver
        sets: `[devices.franka] collision_force_n`) on the Panda, none on the gantry (it has
        no reflex). 0 = off; a value other than 0 needs `robot = "panda"`.
    """

    task: TaskName = "pick_place"
    robot: Literal["gantry", "panda"] = "gantry"
    teaching: Literal["hand", "setpoint"] = "hand"
    teaching_axes: Annotated[list[bool], msgspec.Meta(min_length=6, max_length=6)] = \
        msgspec.field(default_factory=lambda: [True, True, True, False, False, True])
    seed: Annotated[int, msgspec.Meta(ge=0)] = 0
    camera_width: Annotated[int, msgspec.Meta(ge=16, le=4096)] = 640
    camera_height: Annotated[int, msgspec.Meta(ge=16, le=4096)] = 480
    camera_fovy_deg: Annotated[float, msgspec.Meta(gt=10.0, lt=150.0)] = 58.0
    shadows: bool = False
    multisamples: Annotated[int, msgspec.Meta(ge=0, le=16)] = 0
    timestep: Annotated[float, msgspec.Meta(ge=0.0002, le=0.01)] = 0.002
    control_hz: Annotated[float, msgspec.Meta(gt=0.0, le=1000.0)] = 10.0
    # Run no faster than real time, stamped on the system monotonic clock: needed when
    # actors in other processes (on the wall clock) take part.
    realtime: bool = False
    ft_noise_n: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 0.0
    perception_latency_s: PerceptionLatency = 0.0
    arm_driver: Literal["sim", "franka"] = "sim"
    collision_force_n: Annotated[float, msgspec.Meta(ge=0.0, le=1000.0)] | None = None

    def __post_init__(self) -> None:
        if self.arm_driver == "franka" and self.robot != "panda":
            raise ValueError(f"sim.arm_driver = 'franka' drives the simulated Panda: it needs "
                             f"sim.robot = 'panda', not {self.robot!r}")
        if self.collision_force_n and self.robot != "panda":
            raise ValueError(f"sim.collision_force_n is the simulated Panda's collision reflex: "
                             f"it needs sim.robot = 'panda', not {self.robot!r}")

    @property
    def reflex_force_n(self) -> float:
        """The collision reflex's threshold in force, N (0: no reflex): `collision_force_n`
        where set, else the robot's own."""
        if self.collision_force_n is not None:
            return self.collision_force_n
        return PANDA_COLLISION_FORCE_N if self.robot == "panda" else 0.0


class OracleConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[tracker.oracle]`: the simulator's ground truth as a tracker, with tracker-like errors:
    pixel noise (std), full-confidence outliers and dropouts, seeded."""
    noise_px: float = msgspec.field(default=0.0)
    outlier_prob: float = 0.0
    dropout_prob: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.noise_px < 0:
            raise ValueError(f"oracle.noise_px must be >= 0, got {self.noise_px}")
        for name in ("outlier_prob", "dropout_prob"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"oracle.{name} must be in [0, 1], got {p}")


class EpisodesSection(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The `[episodes]` table: the simulator's evaluation (simulation only). count = 0 runs
    the actors once instead."""

    count: Annotated[int, msgspec.Meta(ge=0, le=10000)] = 0
    # Evaluation seeds start here; demo seeds are demo_seed .. demo_seed + demos - 1.
    first_seed: Annotated[int, msgspec.Meta(ge=0)] = 1000
    max_seconds: Annotated[float, msgspec.Meta(gt=0)] = 60.0
    settle_s: Annotated[float, msgspec.Meta(ge=0)] = 1.0
    demos: Annotated[int, msgspec.Meta(ge=1, le=100)] = 6
    demo_seed: Annotated[int, msgspec.Meta(ge=0)] = 0
    demos_dir: str = ""
    rebuild_plan: bool = False
    # How the plan's active points are chosen: the paper's selection (heuristics plus
    # clustering votes, what a robot runs), or the sim's ground truth ("ground_truth": the
    # points on the body each stage moves, a reference to measure the paper's against).
    selection: Literal["paper", "ground_truth"] = "paper"
    # ground_truth selection: keep body points visible in at least this fraction of frames.
    gt_min_visibility: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.25

    def __post_init__(self) -> None:
        if self.count and self.demo_seed <= self.first_seed < self.demo_seed + self.demos:
            raise ValueError(f"first_seed {self.first_seed} is a demo seed "
                             f"({self.demo_seed}..{self.demo_seed + self.demos - 1})")


class _SimFile(msgspec.Struct, forbid_unknown_fields=False):
    sim: SimConfig = msgspec.field(default_factory=SimConfig)


def load_sim_config(path: str | Path) -> SimConfig:
    """Read the `[sim]` table of a TOML file (other tables are ignored); errors name the file."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"sim config {path}: no such file") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"sim config {path}: invalid TOML: {e}") from None
    try:
        return msgspec.convert(raw, _SimFile).sim
    except msgspec.ValidationError as e:
        raise ValueError(f"sim config {path}: {e}") from None
