"""What the simulator lends the plan builder: the world the oracle tracker reads and the
ground-truth selection (`episodes.selection = "ground_truth"`), both sim-only evaluation
aids. `robotap.planning` never imports this; the sim runner and `robotap-plan build` pass
them in."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from robotap.config import RuntimeConfig
    from robotap.motion_plan import MotionPlan
    from robotap.planning.build import SelectionMethod


def selection_method(cfg: RuntimeConfig, world=None) -> SelectionMethod:
    """The selection a config's plan is built with: the paper's on a robot; in the simulator
    the one `episodes.selection` names, recorded with its settings (the ground truth reads
    `world`, a SimWorld, which may be None while only the record is wanted)."""
    from robotap.config import DevicesSection
    from robotap.planning.build import PAPER_SELECTION, SelectionMethod

    episodes = cfg.episodes
    if not isinstance(cfg.devices, DevicesSection):
        if episodes.selection != "paper":
            raise ValueError(f"episodes.selection = {episodes.selection!r} needs the simulator's "
                             "ground truth (devices.backend = \"sim\"); a robot's plan uses "
                             "the paper's selection")
        return PAPER_SELECTION
    settings = {"gt_min_visibility": episodes.gt_min_visibility}
    if episodes.selection == "paper":
        return SelectionMethod("paper", None, settings)

    def make(demos, dense):
        from robotap.sim.evaluation.reference_selection import ground_truth_selector

        return ground_truth_selector(world, demos, dense, episodes.gt_min_visibility)

    return SelectionMethod("ground_truth", make, settings)


def build_plan_for(demo_paths: list[Path], cfg: RuntimeConfig,
                   progress: bool = True, timings: dict[str, float] | None = None
                   ) -> MotionPlan:
    """`planning.build.build_plan_from_files` with the config's tracker and selection, plus
    a SimWorld when the tracker is the oracle or the selection is the ground truth
    (`timings`: the phases' wall seconds, as there)."""
    from robotap.planning.build import build_plan_from_files
    from robotap.tracking.factory import make_tracker

    world = None
    if cfg.tracker.backend == "oracle" or cfg.episodes.selection == "ground_truth":
        from robotap.drivers.sim.devices import SimWorld

        world = SimWorld.create(cfg.sim)
    return build_plan_from_files(demo_paths, cfg, make_tracker(cfg.tracker, world),
                                 selection_method(cfg, world), progress=progress,
                                 timings=timings)
