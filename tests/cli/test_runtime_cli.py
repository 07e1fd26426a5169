import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

ENV = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def runtime(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "robotap.cli.runtime", *args], cwd=REPO,
                          env=ENV, capture_output=True, text=True, timeout=timeout)


def test_demo_config_runs_the_sim_actors_and_prints_a_summary():
    p = runtime("--config", "configs/demo.toml", "--duration", "1.0",
                "--set", "sim.camera_width=160", "--set", "sim.camera_height=120")
    assert p.returncode == 0, p.stderr
    out = p.stdout
    assert "run ended after" in out and "duration 1 s reached" in out
    rows = {line.split()[0]: line.split()[1:] for line in out.splitlines()
            if line.startswith(("camera/frame", "arm/command", "ft/wrench"))}
    assert 9 <= int(rows["camera/frame"][0]) <= 11      # 10 fps for 1 simulated second
    assert 45 <= int(rows["ft/wrench"][0]) <= 51        # 50 Hz
    assert int(rows["arm/command"][0]) >= 9             # the watchdog ticks at 10 Hz


def test_bad_config_exits_2_with_one_line_per_problem(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[runtime]\nactors = ['camera', 'teleporter']\n[control.limits]\nmax_linear_speed = -1\n")
    p = runtime("--config", str(bad))
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert any("$.control.limits.max_linear_speed: Expected `float` > 0.0" in ln for ln in lines)
    p = runtime("--config", str(tmp_path / "missing.toml"))
    assert p.returncode == 2 and "config file not found" in p.stderr


def test_unknown_actor_and_bad_only_are_config_errors(tmp_path):
    cfg = tmp_path / "a.toml"
    cfg.write_text("[runtime]\nactors = ['camera', 'teleporter']\n")
    p = runtime("--config", str(cfg))
    assert p.returncode == 2 and "$.runtime.actors[1]: unknown actor 'teleporter'" in p.stderr
    p = runtime("--config", "configs/demo.toml", "--only", "tracker")
    assert p.returncode == 2 and "--only: 'tracker' is not among runtime.actors" in p.stderr


def test_demos_that_cannot_make_a_plan_exit_3_naming_the_stage(tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text(f"""
include = ["{REPO}/configs/sim_pick_place.toml"]
[sim]
camera_width = 96
camera_height = 72
[tracker]
backend = "oracle"
[planning]
min_points = 100000
cache_dir = "{tmp_path}/cache"
[planning.dense]
points = 128
[plan]
path = "{tmp_path}/p.plan"
[episodes]
selection = "ground_truth"
count = 1
demos = 2
demos_dir = "{tmp_path}/demos"
""")
    p = runtime("--config", str(cfg), timeout=300)
    assert p.returncode == 3, p.stderr[-2000:]
    assert "could not build the plan: servo stage 0" in p.stderr
    assert "need 100000" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "p.plan").exists()  # nothing half-written


def test_each_run_gets_its_own_folder_with_config_log_and_summary(tmp_path):
    import json

    args = ("--config", "configs/demo.toml", "--duration", "0.5", "--set",
            "sim.camera_width=160", "--set", "sim.camera_height=120", "--set",
            f'runtime.runs_dir="{tmp_path}"')
    first, second = runtime(*args), runtime(*args)
    assert first.returncode == 0 and second.returncode == 0, first.stderr + second.stderr
    runs = sorted((tmp_path / "demo").iterdir())
    assert len(runs) == 2  # never overwritten, even within one second
    for run in runs:
        assert {"config.json", "run.log", "summary.json"} <= {p.name for p in run.iterdir()}
        cfg = json.loads((run / "config.json").read_text())
        assert cfg["sim"]["camera_width"] == 160 and cfg["runtime"]["actors"][0] == "camera"
        summary = json.loads((run / "summary.json").read_text())
        assert summary["stop_reason"] == "duration 0.5 s reached"
        assert summary["topics"]["camera/frame"]["published"] >= 4
    p = runtime("--config", "configs/demo.toml", "--print-config", "--set",
                'sim.perception_latency_s="measured"')
    assert p.returncode == 0 and json.loads(p.stdout)["sim"]["perception_latency_s"] == "measured"


def test_the_panda_without_its_model_files_exits_3_saying_how_to_fetch_them(tmp_path):
    env = {**ENV, "ROBOTAP_ASSETS": str(tmp_path / "none")}
    p = subprocess.run([sys.executable, "-m", "robotap.cli.runtime", "--config",
                        str(REPO / "configs" / "sim_pick_place.toml"), "--set", "sim.robot=panda",
                        "--set", "episodes.count=1", "--set", f"episodes.demos_dir={tmp_path}/d"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 3, p.stderr[-2000:]
    assert "could not start" in p.stderr and "robotap-sim assets" in p.stderr
    assert "Traceback" not in p.stderr
