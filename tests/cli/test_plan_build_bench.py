"""`robotap-bench plan_build`: a plan build timed by phase, its digest the plan's."""

import json

import pytest

from robotap.cli.bench import main as bench_main

pytestmark = pytest.mark.slow


def test_plan_build_times_every_phase_and_names_the_plan(tmp_path, capsys):
    # The oracle tracker and the ground-truth selection keep it to seconds; the phases are
    # the same code whatever tracks and selects.
    small = ["--set", "sim.camera_width=160", "--set", "sim.camera_height=120",
             "--set", "episodes.demos=4", "--set", f'episodes.demos_dir="{tmp_path / "demos"}"',
             "--set", 'tracker.backend="oracle"', "--set", 'episodes.selection="ground_truth"']
    assert bench_main(["plan_build", *small, "--repeat", "2"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    row = json.loads(out[-1])
    assert row["bench"] == "plan_build" and row["builds"] == 2 and row["cache"] == "cold"
    assert row["same_plan_every_build"] is True and len(row["plan_digest"]) == 64
    phases = ["tracking_s", "clustering_and_selection_s", "extra_tracking_s", "stages_s"]
    assert all(row[p] >= 0.0 for p in phases)
    # The phases are the build: their medians add up to about the total's.
    assert 0.8 * row["total_s"] <= sum(row[p] for p in phases) <= 1.2 * row["total_s"]
    assert row["tracking_s"] > 0.1 and row["stages"] >= 3
    assert any(line.startswith("plan digest: " + row["plan_digest"][:12]) for line in out)
    assert len(row["total_s_each"]) == 2 and "rebuild_total_s" not in row  # cold: no rebuilds

    # Warm: the second build finds the first one's tracks in the cache.
    assert bench_main(["plan_build", *small, "--cache", "warm", "--repeat", "2"]) == 0
    warm = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert warm["plan_digest"] == row["plan_digest"] and warm["same_plan_every_build"]
    assert warm["rebuild_total_s"] < warm["first_total_s"]


def test_plan_build_refuses_a_repeat_below_one(capsys):
    with pytest.raises(SystemExit):
        bench_main(["plan_build", "--repeat", "0"])
    assert "--repeat 0" in capsys.readouterr().err
