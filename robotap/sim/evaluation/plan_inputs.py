"""What the simulator lends the plan builder: the world the oracle tracker reads and the
ground-truth selection (`planning.selection = "ground_truth"`), both sim-only evaluation
aids. `robotap.planning` never imports this; the sim runner and `robotap-plan build` pass
them in."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from robotap.config import RuntimeConfig
    from robotap.motion_plan import MotionPlan


def build_plan_for(demo_paths: list[Path], cfg: RuntimeConfig,
                   progress: bool = True) -> MotionPlan:
    """`planning.build.build_plan_from_files` with the config's tracker, plus a SimWorld
    when the tracker is the oracle or the selection is the ground truth."""
    from robotap.planning.build import build_plan_from_files
    from robotap.tracking.factory import make_tracker

    world = None
    if cfg.tracker.backend == "oracle" or cfg.planning.selection == "ground_truth":
        from robotap.drivers.sim.devices import SimWorld

        world = SimWorld.create(cfg.sim)
    selector_for = None
    if cfg.planning.selection == "ground_truth":
        from robotap.sim.evaluation.reference_selection import ground_truth_selector

        def selector_for(demos, dense):
            return ground_truth_selector(world, demos, dense, cfg.planning)

    return build_plan_from_files(demo_paths, cfg, make_tracker(cfg.tracker, world),
                                 selector_for, progress=progress)
