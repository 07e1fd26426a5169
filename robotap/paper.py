"""The paper's constants (RoboTAP, Vecerik et al. 2023, `../shared/paper/robotap_paper.tex`),
as the config keys that hold them. `configs/paper.toml` sets every one of them;
`tests/runtime/test_paper_profile.py` holds the two together, and docs/extensions.md tables
them next to the defaults.

Where the paper gives no number (servo gains "tuned for stability", the 4-DoF action of its
real-robot runs, the camera intrinsics) there is no entry: those stay the library's.
"""

from __future__ import annotations

from typing import Any, NamedTuple


class PaperConstant(NamedTuple):
    """key: dotted config path (`control.targets.follow_threshold_px`); value: the paper's;
    where: the passage that gives it."""

    key: str
    value: Any
    where: str


_CONTROLLER = "App. Controller Implementation Details"
_MOTION = "App. Extracting motion from demonstrations"
_SELECTION = "App. Extracting motion from demonstrations, Active point extraction"
_CLUSTER = ("App. Clustering Implementation Details; the schedule of its public code "
            "(shared/specs/clustering SPEC 9-10, the demo's K_max 12, K_fin 7)")

PAPER_CONSTANTS: tuple[PaperConstant, ...] = (
    # Execution: 10 Hz wrist camera and control.
    PaperConstant("camera.fps", 10.0, "Sec. Robot Setup: the control signal sent at 10 Hz"),
    PaperConstant("sequencer.period_s", 0.1, "Sec. Robot Setup: 10 Hz"),
    # The controller.
    PaperConstant("control.servo.selection.top_fraction", 0.3,
                  f"{_CONTROLLER}, Point selection: the 30 % most visible"),
    PaperConstant("control.servo.selection.reject_outliers", False,
                  f"{_CONTROLLER}, Point selection: visibility only"),
    PaperConstant("control.servo.law.bidirectional", True,
                  f"{_CONTROLLER}, Eq. velocity_controller: (v_vs - v_bar_vs) / 2"),
    PaperConstant("control.servo.law.orthogonalize", True,
                  f"{_CONTROLLER}: Gram-Schmidt of the last columns against x, y"),
    PaperConstant("control.servo.approach_gate_px", 0.0,
                  f"{_CONTROLLER}: every axis from the law alone"),
    PaperConstant("control.servo.contact_guard_n", 0.0,
                  f"{_CONTROLLER}: the servo takes no force input (the Franka's reflex guards contact)"),
    PaperConstant("control.servo.rotation_watch.after_rad", 0.0,
                  f"{_CONTROLLER}: rz from the law whatever the points do"),
    PaperConstant("control.ride_watch.after_m", 0.0,
                  f"{_CONTROLLER}: every visible point servoed, whether or not it moves with "
                  "the scene"),
    PaperConstant("control.targets.error_percentile", 30.0,
                  f"{_CONTROLLER}, Target selection: the 30th percentile"),
    PaperConstant("control.targets.final_error_percentile", 30.0,
                  f"{_CONTROLLER}: one percentile for both phases"),
    PaperConstant("control.targets.follow_threshold_px", 12.0,
                  f"{_CONTROLLER}: 12 pixels in phase 1"),
    PaperConstant("control.targets.follow_threshold_growth", 1.0,
                  f"{_CONTROLLER}: the growth is for phase 2 only"),
    PaperConstant("control.targets.final_threshold_px", 2.0,
                  f"{_CONTROLLER}: 2 pixels in phase 2"),
    PaperConstant("control.targets.final_threshold_growth", 1.01,
                  f"{_CONTROLLER}: x1.01 per step in phase 2"),
    PaperConstant("control.targets.final_target", "mean",
                  f"{_CONTROLLER}: the visibility-weighted average across demos"),
    PaperConstant("control.targets.final_settle_s", 0.0,
                  f"{_CONTROLLER}: phase 2 ends when the growing threshold is met"),
    PaperConstant("control.search.yaw_rate", 0.0, "Sec. Robot controller: no search when points are lost"),
    PaperConstant("control.retry.max_retries", 0, "Sec. Conclusion: executed without re-planning"),
    PaperConstant("control.reacquire.after_s", 0.0,
                  "Sec. TAPIR: every query matched against the whole frame at each step"),
    # The force phase.
    PaperConstant("control.force.target_force_n", 1.5, f"{_MOTION}: a force of 1.5 N"),
    PaperConstant("control.force.tolerance_n", 0.3, f"{_MOTION}: within +-0.3 N"),
    PaperConstant("planning.force_target", "paper", f"{_MOTION}: 1.5 N whatever the demos"),
    PaperConstant("planning.force_target_n", 1.5, f"{_MOTION}: 1.5 N"),
    # The plan builder.
    PaperConstant("episodes.selection", "paper", "Sec. Temporal and Spatial Decomposition"),
    PaperConstant("planning.max_points", 128, f"{_SELECTION}: at most 128 points"),
    PaperConstant("planning.thresholds", "lego_stack",
                  f"{_SELECTION}, table of parameters (a row per task; pick your task's)"),
    PaperConstant("planning.consistent_bank", False,
                  f"{_SELECTION}: every point of the voted clusters"),
    PaperConstant("planning.rigid_bank_px", 0.0,
                  f"{_SELECTION}: every point of the voted clusters"),
    PaperConstant("planning.bank_from", "clusters",
                  f"{_SELECTION}: the voted clusters' points"),
    PaperConstant("planning.clean_tracks", False, f"{_SELECTION}: no track cleaning"),
    PaperConstant("planning.stage_queries", "dense", "Sec. Temporal and Spatial Decomposition: one query per point"),
    PaperConstant("planning.final_queries", "none",
                  "Sec. Temporal and Spatial Decomposition: one query set per stage"),
    PaperConstant("planning.densify_points", 0, "Sec. Temporal and Spatial Decomposition: randomly selected points"),
    PaperConstant("planning.max_clusters", 12, _CLUSTER),
    PaperConstant("planning.final_clusters", 7, _CLUSTER),
    PaperConstant("planning.cluster.steps_per_phase", 500, _CLUSTER),
    PaperConstant("planning.cluster.learning_rate", 0.05, _CLUSTER),
    PaperConstant("planning.cluster.loss_frames", 1024, _CLUSTER),
    PaperConstant("planning.cluster.train_centroids", True,
                  "App. Clustering: a bank of 384 centroids, learned"),
    PaperConstant("planning.cluster.refine_steps", 0, _CLUSTER),
    PaperConstant("planning.cluster.fit_first", False, _CLUSTER),
    PaperConstant("planning.cluster.depth_penalty", "reference", _CLUSTER),
    PaperConstant("planning.cluster.point_fit", 0.0, _CLUSTER),
    PaperConstant("planning.cluster.restarts", 1, _CLUSTER),
    PaperConstant("planning.cluster.frame_stride", 1, _CLUSTER),
    PaperConstant("planning.cluster.max_points", 0, _CLUSTER),
)


def config_value(config: Any, key: str) -> Any:
    """The value at dotted `key` of a decoded config (attributes all the way down)."""
    value = config
    for part in key.split("."):
        value = getattr(value, part)
    return value


def _shown(value: Any) -> str:
    if value is None:
        return "unset"
    if isinstance(value, bool):
        return "true" if value else "false"  # as in a TOML file
    return repr(value).replace("'", '"')


def defaults_table(sim_config: Any, library_config: Any) -> str:
    """The markdown table of docs/extensions.md: each paper constant, the library's default
    and a sim config's value (`python -m robotap.paper` prints it for sim_pick_place)."""
    rows = ["| key | paper | library default | `configs/sim_pick_place.toml` |",
            "| --- | --- | --- | --- |"]
    for c in PAPER_CONSTANTS:
        rows.append(f"| `{c.key}` | {_shown(c.value)} | {_shown(config_value(library_config, c.key))} "
                    f"| {_shown(config_value(sim_config, c.key))} |")
    return "\n".join(rows) + "\n"


if __name__ == "__main__":
    from robotap.config import RuntimeConfig
    from robotap.config_loader import load_config

    print(defaults_table(load_config("configs/sim_pick_place.toml", RuntimeConfig),
                         RuntimeConfig()), end="")
