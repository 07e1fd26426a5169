"""The runtime config: one Struct per TOML table, composed from the structs that live next to
the code they configure. `robotap-runtime --config FILE` decodes a file into `RuntimeConfig`.

Light by contract: importing this module loads no MuJoCo, JAX, OpenCV, Rerun or zenoh
(tests/runtime/test_light_config.py), so a robot-side or tracker-only process reads its TOML
without paying for the others."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, ClassVar, Literal

import msgspec

from robotap.actors.devices import CameraActorConfig, ForceTorqueActorConfig, GripperActorConfig
from robotap.actors.recorder import RecorderConfig
from robotap.actors.sequencer import SequencerConfig
from robotap.actors.supervisor import RestartPolicy
from robotap.algorithms.arm_watchdog import WatchdogConfig
from robotap.algorithms.stage_machine import StageMachineParams
from robotap.bus.config import BusConfig
from robotap.drivers.hardware_config import HardwareConfig
from robotap.monitor_config import RerunConfig
from robotap.planning.config import PlanningSection
from robotap.scheduling import ProcessPriority
from robotap.sim.config import EpisodesSection, SimConfig
from robotap.tracking.config import TrackerSection

Seconds = Annotated[float, msgspec.Meta(gt=0)]


class RunSection(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """The `[runtime]` table."""

    # Actors this process starts (before `--only` narrows it).
    actors: list[str] = msgspec.field(default_factory=lambda: ["camera", "arm"])
    # Stop after this long (None: run until the task ends or a signal). Simulated seconds
    # when devices.backend = "sim".
    duration_s: Seconds | None = None
    # Print a status line this often (wall-clock seconds).
    status_period_s: Seconds = 2.0
    log_level: str = "INFO"
    # Folder for run artefacts (recordings, summaries); one subfolder per run.
    runs_dir: str = "runs"
    # Python's GIL switch interval, s (sys.setswitchinterval). The control path shares the
    # interpreter with worker threads (the Rerun logger, a tracker in a thread). Measured on
    # the sim (320x240, 2 episodes): 0.005 (Python's default) p50 1.96 ms, p99 4.51 ms;
    # 0.0005 p50 1.96, p99 4.91 ms (more switches interleave the monitor into the chain).
    gil_switch_interval_s: Annotated[float, msgspec.Meta(gt=0.0, le=0.1)] = 0.005
    # Log every message this process publishes or receives, lossless, to `bus.log` in the
    # run's folder (`robotap/runlog.py`; `robotap-replay` re-runs actors against it). Frames
    # are most of it: 0.9 MB each at 640x480, 9 MB/s at 10 Hz.
    bus_log: bool = False
    # This process's CPU scheduling (`robotap/scheduling.py`): "default", "nice" or a
    # real-time "fifo"/"rr". With both cores kept busy by other processes the sim's
    # capture-to-command p99 was 13.2 ms at "default" and 4.64 ms at "fifo" (one run pair,
    # README, "Latency").
    priority: ProcessPriority = ProcessPriority()

    def __post_init__(self) -> None:
        if len(set(self.actors)) != len(self.actors):
            raise ValueError(f"actors listed twice in {self.actors}")
        if self.log_level.upper() not in ("DEBUG", "INFO", "WARNING", "ERROR"):
            raise ValueError(f"log_level {self.log_level!r}: one of DEBUG, INFO, WARNING, ERROR")


class DevicesSection(msgspec.Struct, forbid_unknown_fields=True, frozen=True,
                     tag_field="backend", tag="sim"):
    """The `[devices]` table with `backend = "sim"`: the MuJoCo world of the `[sim]` table.
    `backend = "hardware"` is `robotap.drivers.hardware_config.HardwareConfig` instead."""


class ArmSection(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """The `[arm]` table: the watchdog every command passes through (the velocity limits are
    `[control.limits]`, one set for the stage machine and the arm)."""

    dof: Literal[4, 6] = 4
    watchdog: WatchdogConfig = WatchdogConfig()


class PlanSection(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """The `[plan]` table: the motion plan the sequencer, tracker and servo run."""

    path: str = ""


class RuntimeConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    runtime: RunSection = RunSection()
    bus: BusConfig = BusConfig()
    supervisor: RestartPolicy = RestartPolicy()
    devices: DevicesSection | HardwareConfig = DevicesSection()
    sim: SimConfig = SimConfig()
    camera: CameraActorConfig = CameraActorConfig()
    gripper: GripperActorConfig = GripperActorConfig()
    ft: ForceTorqueActorConfig = ForceTorqueActorConfig()
    arm: ArmSection = ArmSection()
    plan: PlanSection = PlanSection()
    tracker: TrackerSection = TrackerSection()
    control: StageMachineParams = StageMachineParams()
    sequencer: SequencerConfig = SequencerConfig()
    monitor: RerunConfig = RerunConfig()
    episodes: EpisodesSection = EpisodesSection()
    recorder: RecorderConfig = RecorderConfig()
    planning: PlanningSection = PlanningSection()

    # Settings that moved to another table: a config that still has one is told where
    # (`config_loader.decode_layers`).
    moved_settings: ClassVar[dict[str, str]] = {
        "planning.selection": "episodes.selection",
        "planning.gt_min_visibility": "episodes.gt_min_visibility"}


def plan_path(cfg: RuntimeConfig) -> Path:
    """The plan a run uses: `plan.path`, or the simulated task's default
    `plans/sim_<task>_<tracker backend>.plan` (`plans/sim_<task>_panda_<tracker>.plan` on the
    simulated Panda: its demos are other demos)."""
    robot = "" if cfg.sim.robot == "gantry" else f"{cfg.sim.robot}_"
    return Path(cfg.plan.path or f"plans/sim_{cfg.sim.task}_{robot}{cfg.tracker.backend}.plan")
