"""`configs/paper.toml` is the paper: every constant of `robotap.paper` (and the numbers the
paper prints, written out here) holds in a task config that includes the profile last, over
the sim configs' extensions. The library's controller defaults are the paper's too."""

import pytest

from robotap.algorithms.plan_thresholds import PRESETS
from robotap.config import RuntimeConfig
from robotap.config_loader import load_config
from robotap.paper import PAPER_CONSTANTS, config_value

from ..conftest import REPO

TASKS = ["pick_place", "stack", "insert", "press_slide"]


def _profiled(tmp_path, task: str) -> RuntimeConfig:
    cfg = tmp_path / f"paper_{task}.toml"
    cfg.write_text(f'include = ["{REPO}/configs/sim_{task}.toml", "{REPO}/configs/paper.toml"]\n')
    return load_config(cfg, RuntimeConfig)


@pytest.mark.parametrize("task", TASKS)
def test_the_profile_holds_every_paper_constant_over_a_task_config(tmp_path, task):
    cfg = _profiled(tmp_path, task)
    wrong = {c.key: config_value(cfg, c.key) for c in PAPER_CONSTANTS
             if config_value(cfg, c.key) != c.value}
    assert not wrong, wrong
    # The sim config turned these extensions on; the profile turns them off.
    base = load_config(REPO / f"configs/sim_{task}.toml", RuntimeConfig)
    assert base.control.search.yaw_rate > 0 and cfg.control.search.yaw_rate == 0


def test_the_constants_are_the_numbers_the_paper_prints(tmp_path):
    cfg = _profiled(tmp_path, "pick_place")
    t, f = cfg.control.targets, cfg.control.force
    assert (t.follow_threshold_px, t.final_threshold_px, t.final_threshold_growth) == (12, 2, 1.01)
    assert t.error_percentile == 30 and cfg.control.servo.selection.top_fraction == 0.3
    assert (f.target_force_n, f.tolerance_n, cfg.planning.force_target_n) == (1.5, 0.3, 1.5)
    assert cfg.planning.max_points == 128 and cfg.camera.fps == 10
    # The "Lego stack" row of the paper's table, column by column.
    row = PRESETS[cfg.planning.thresholds]
    assert (row.gripper_open, row.max_force, row.saliency, row.is_gripper, row.cross_demo_var,
            row.avg_err_removal, row.multi_cluster, row.second_pass_saliency, row.closest_k,
            row.dist) == (0.15, 40, 0.5, 0.5, 30, 0.01, 0.5, 0.9, 3, 30)
    # The reference clustering's schedule: 12 clusters by splitting, deleted to 7.
    assert (cfg.planning.max_clusters, cfg.planning.final_clusters) == (12, 7)
    assert cfg.planning.cluster.steps_per_phase == 500


def test_the_library_controller_defaults_are_the_papers():
    cfg = RuntimeConfig()
    differ = {c.key for c in PAPER_CONSTANTS if c.key.startswith("control.")
              and config_value(cfg, c.key) != c.value}
    # The only one: a final-phase percentile left unset means "the follow phase's" (30).
    assert differ == {"control.targets.final_error_percentile"}
    assert cfg.control.targets.final_error_percentile is None


def test_the_docs_table_is_the_one_the_code_prints():
    # docs/extensions.md shows `python -m robotap.paper`; a changed default must change it.
    from robotap.paper import defaults_table
    table = defaults_table(load_config(REPO / "configs/sim_pick_place.toml", RuntimeConfig),
                           RuntimeConfig())
    assert table in (REPO / "docs/extensions.md").read_text()
