"""One short end-to-end RoboTAP run in simulation, as the README's demo does it: scripted demos
-> motion plan -> an evaluation episode on a new seed, every actor over a real zenoh session,
overlays recorded to Rerun and read back. Small images and the oracle tracker keep it short."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

from rerun.chunk import RrdReader

REPO = Path(__file__).resolve().parents[2]


def test_pick_place_episode_end_to_end(tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text(textwrap.dedent(f"""
        include = ["{REPO}/configs/sim_pick_place.toml"]
        [runtime]
        actors = ["camera", "tracker", "sequencer", "servo", "gripper", "ft", "force", "arm", "monitor"]
        runs_dir = "{tmp_path}/runs"
        [sim]
        camera_width = 320
        camera_height = 240
        [tracker]
        backend = "oracle"
        [planning]
        selection = "ground_truth"
        cache_dir = "{tmp_path}/cache"
        [planning.dense]
        points = 512
        [plan]
        path = "{tmp_path}/pick_place.plan"
        [episodes]
        count = 1
        demos = 2
        demos_dir = "{tmp_path}/demos"
        max_seconds = 45
    """))
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    p = subprocess.run([sys.executable, "-m", "robotap.cli.runtime", "--config", str(cfg)],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    assert summary["task"] == "pick_place" and summary["episodes"] == 1
    assert summary["successes"] == 1, p.stdout[-3000:]
    assert summary["placement_error_mm_median"] < 15.0
    assert summary["latency_ms_p99"] is not None
    assert (tmp_path / "pick_place.plan").exists()
    assert len(list((tmp_path / "demos").glob("*.npz"))) == 2
    [rrd] = list((tmp_path / "runs").rglob("*.rrd"))
    entities = {str(c.entity_path) for c in RrdReader(rrd).stream().to_chunks()}
    assert {"/camera/image", "/camera/points", "/camera/goals", "/camera/motion", "/stage"} <= entities
    assert not list((tmp_path / "runs").rglob("*.partial"))
