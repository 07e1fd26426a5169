"""Reproducibility is a property of the code, tested: the same commit, config and seed give the
same plan (byte-exact digest) and the same episode (outcome record, final physics state),
whatever else the machine is doing and wherever the episode falls in a batch. Each thing is
done twice, the second time with a CPU hog alongside (and the episode
alone instead of second of two), on the demo's own path: the classical tracker, the paper's
selection (motion clustering in JAX), perception latency on. Small images and a short
clustering schedule keep it to a few minutes."""

import contextlib
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


@contextlib.contextmanager
def cpu_hog(processes: int = 1):
    """A busy loop in another process (one of this machine's 2 cores, the other the test's
    own: the suite may run two tests at once) for as long as the block runs."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(processes)]
    try:
        yield
    finally:
        for h in hogs:
            h.kill()
            h.wait()


def run(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], cwd=REPO, env=ENV, capture_output=True,
                          text=True, timeout=timeout)


def plan_digest(path: Path) -> str:
    p = run("robotap.cli.plan", "show", str(path), timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    [digest] = re.findall(r"^digest: sha256:([0-9a-f]{64})$", p.stdout, re.M)
    return digest


@pytest.fixture(scope="module")
def small_task(tmp_path_factory):
    root = tmp_path_factory.mktemp("repro")
    cfg = root / "run.toml"
    cfg.write_text(textwrap.dedent(f"""
        include = ["{REPO}/configs/sim_pick_place.toml"]
        [runtime]
        runs_dir = "{root}/runs_a"
        [sim]
        camera_width = 320
        camera_height = 240
        perception_latency_s = 0.1
        [tracker]
        backend = "classical"
        [planning]
        cache_dir = "{root}/cache_a"
        densify_points = 32
        [planning.dense]
        points = 384
        [planning.cluster]
        steps_per_phase = 40
        refine_steps = 60
        restarts = 1
        frame_stride = 4
        max_points = 256
        loss_frames = 48
        train_centroids = false
        [plan]
        path = "{root}/a.plan"
        [episodes]
        selection = "paper"
        count = 2
        first_seed = 1000
        demos = 2
        demos_dir = "{root}/demos"
        max_seconds = 12
        [monitor]
        sink = "none"
    """))
    # Demos, plan A and episode A, on a machine left alone.
    p = run("robotap.cli.runtime", "--config", str(cfg))
    assert p.returncode == 0, (p.stdout + p.stderr)[-4000:]
    return root, cfg, p.stdout


def outcome(runs_dir: Path, seed: int) -> dict:
    [path] = list(runs_dir.rglob(f"episode_{seed:05d}/outcome.json"))
    record = json.loads(path.read_text())
    record.pop("recording")
    return record


def test_a_plan_built_again_under_load_is_byte_identical(small_task):
    root, cfg, out = small_task
    first = plan_digest(root / "a.plan")
    assert f"plan digest sha256:{first}" in out
    with cpu_hog():
        p = run("robotap.cli.plan", "build", "--demos", str(root / "demos"), "--config",
                str(cfg), "--out", str(root / "b.plan"),
                "--set", f'planning.cache_dir="{root}/cache_b"')  # nothing cached: all again
    assert p.returncode == 0, p.stderr[-3000:]
    assert list((root / "cache_b").iterdir()), "the second build reused nothing"
    assert plan_digest(root / "b.plan") == first


def test_an_episode_run_again_alone_and_under_load_has_the_same_outcome_record(small_task):
    root, cfg, _ = small_task
    a = outcome(root / "runs_a", 1001)  # the second episode of the first run
    assert a["state_digest"] and a["plan_digest"] == plan_digest(root / "a.plan")
    assert a["seed"] == 1001 and outcome(root / "runs_a", 1000)["state_digest"] != a["state_digest"]
    with cpu_hog():
        p = run("robotap.cli.runtime", "--config", str(cfg), "--set", "episodes.count=1",
                "--set", "episodes.first_seed=1001",
                "--set", f'runtime.runs_dir="{root}/runs_b"')
    assert p.returncode == 0, (p.stdout + p.stderr)[-4000:]
    assert outcome(root / "runs_b", 1001) == a
    summary = json.loads((root / "runs_b" / "sim_pick_place" / "summary.json").read_text())
    assert summary["perception_latency_s"] == 0.1 and summary["episodes"] == 1
