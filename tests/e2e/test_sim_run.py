"""End-to-end RoboTAP runs in simulation, as the README's demo does them: scripted demos ->
motion plan -> evaluation episodes on new seeds, every actor over real zenoh sessions,
overlays recorded to Rerun and read back. Small images and the oracle tracker keep it short.

One module-scoped run records the demos and builds the plan; the multi-process tests reuse
them, splitting the actors over two processes on loopback."""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from rerun.chunk import RrdReader

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
DEVICES = "camera,tracker,gripper,ft,arm,monitor"   # the robot side (owns the sim world)
BRAIN = "sequencer,servo,force"                     # the decision side


def runtime(cfg: Path, *args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "robotap.cli.runtime", "--config", str(cfg),
                             *args], cwd=REPO, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **kw)


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    cfg = root / "run.toml"
    cfg.write_text(textwrap.dedent(f"""
        include = ["{REPO}/configs/sim_pick_place.toml"]
        [runtime]
        runs_dir = "{root}/runs"
        [sim]
        camera_width = 320
        camera_height = 240
        [tracker]
        backend = "oracle"
        [planning]
        cache_dir = "{root}/cache"
        [planning.dense]
        points = 512
        [plan]
        path = "{root}/pick_place.plan"
        [episodes]
        selection = "ground_truth"
        count = 1
        demos = 4
        demos_dir = "{root}/demos"
        max_seconds = 45
    """))
    p = runtime(cfg)
    out, _ = p.communicate(timeout=600)
    return root, cfg, p.returncode, out


def test_pick_place_episode_end_to_end(world):
    root, _, code, out = world
    assert code == 0, out[-4000:]
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["task"] == "pick_place" and summary["episodes"] == 1
    # The plan ran to its end and the cube, which started 10-30 cm away, is on the pad within
    # the task's 15 mm (4 demos at 320x240: 0.4, 1.6 and 1.9 mm on seeds 1000-1002).
    assert "plan succeeded (all" in out, out[-3000:]
    assert summary["successes"] == 1, out[-3000:]
    assert summary["placement_error_mm_median"] < 15.0, out[-3000:]
    assert summary["latency_ms_p99"] is not None
    assert summary["score_medians"]["placement_error_mm"] == summary["placement_error_mm_median"]
    assert (root / "pick_place.plan").exists()
    assert len(list((root / "demos").glob("*.npz"))) == 4
    [rrd] = list((root / "runs").rglob("episode_01000.rrd"))
    entities = {str(c.entity_path) for c in RrdReader(rrd).stream().to_chunks()}
    assert {"/camera/image", "/camera/points", "/camera/goals", "/camera/motion", "/stage",
            "/commands"} <= entities
    assert not list((root / "runs").rglob("*.partial"))


def split_config(root: Path, base: Path, seed: int, bus: str = "", name: str = "") -> Path:
    cfg = root / f"split_{seed}{name}.toml"
    cfg.write_text(textwrap.dedent(f"""
        include = ["{base}"]
        [sim]
        realtime = true           # the other process is on the wall clock
        [episodes]
        first_seed = {seed}
        max_seconds = 90          # real time here: a loaded machine runs the sim slower
        [arm.watchdog]
        required_actors = ["sequencer", "servo"]
        heartbeat_timeout_s = 1.0
        [sequencer]
        tracks_timeout_s = 10.0   # a loaded CI machine can stall the sim process for seconds
    """) + bus)
    return cfg


def secure_bus(certs: Path, name: str) -> str:
    """`[bus.tls]` and `[bus.access]` for one identity, as docs/security.md's worked example."""
    return textwrap.dedent(f"""
        [bus.tls]
        root_ca_certificate = "{certs / 'ca.pem'}"
        certificate = "{certs / f'{name}.pem'}"
        private_key = "{certs / f'{name}.key'}"
        [bus.access]
        publishers = ["robot", "brain"]
        readers = ["viewer"]
    """)


def test_two_processes_on_loopback_run_an_episode_under_mtls(world, certs):
    """The authorised split run: robot and brain on mutual TLS with access control (the
    setting for two hosts; tests/bus/test_bus_security.py shows that others cannot join or
    move the arm)."""
    root, base, code, _ = world
    assert code == 0
    robot_cfg = split_config(root, base, 2000, secure_bus(certs, "robot"), "_robot")
    brain_cfg = split_config(root, base, 2000, secure_bus(certs, "brain"), "_brain")
    ep = free_endpoint().replace("tcp/127.0.0.1", "tls/localhost")
    robot = runtime(robot_cfg, "--only", DEVICES, "--listen", ep)
    time.sleep(1.0)
    brain = runtime(brain_cfg, "--only", BRAIN, "--connect", ep)
    try:
        out, _ = robot.communicate(timeout=300)
        brain_out, _ = brain.communicate(timeout=60)
    finally:
        for p in (robot, brain):
            if p.poll() is None:
                p.kill()
    assert robot.returncode == 0, out[-4000:]
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["placement_error_mm_median"] < 15.0, out[-4000:] + brain_out[-2000:]
    assert "plan succeeded" in brain_out, brain_out[-3000:]
    # The robot side measured latency across the process boundary from message stamps.
    assert summary["latency_ms_p99"] is not None
    assert summary["score_medians"]["placement_error_mm"] == summary["placement_error_mm_median"]


def test_killing_the_brain_stops_the_arm_and_ends_the_run_clearly(world):
    root, base, code, _ = world
    assert code == 0
    cfg = split_config(root, base, 3000)
    ep = free_endpoint()
    robot = runtime(cfg, "--only", DEVICES, "--listen", ep, "--log-level", "INFO")
    time.sleep(1.0)
    brain = runtime(cfg, "--only", BRAIN, "--connect", ep)
    try:
        # Wait until the brain is up (its banner comes once its config is loaded), then let
        # it servo for a while: mid-reach.
        assert brain.stdout.readline().startswith("robotap-runtime: actors"), "brain did not start"
        time.sleep(6.0)
        assert robot.poll() is None and brain.poll() is None
        os.kill(brain.pid, signal.SIGKILL)
        out, _ = robot.communicate(timeout=120)
    finally:
        for p in (robot, brain):
            if p.poll() is None:
                p.kill()
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["successes"] == 0
    # The servo commands stop with the brain: the arm is stopped when the last one goes
    # stale, by the next watchdog tick (one 0.1 s control period after the 0.15 s timeout).
    stale = [float(a) for a in re.findall(r"arm stopped: servo command stale \(([\d.]+) s old\)", out)]
    assert stale, out[-4000:]
    assert stale[-1] <= 0.15 + 0.1 + 0.05, stale
    # Then the silent actors latch a protective stop, and the episode ends with that reason.
    assert re.search(r"protective stop: actor (sequencer|servo) silent", out), out[-4000:]
    assert re.search(r"FAILURE \| plan running \(protective stop: actor (sequencer|servo) silent", out), out[-4000:]


def test_plan_build_and_show_commands(world, tmp_path):
    root, cfg, code, _ = world
    assert code == 0
    out = tmp_path / "again.plan"
    p = subprocess.run([sys.executable, "-m", "robotap.cli.plan", "build", "--demos",
                        str(root / "demos"), "--config", str(cfg), "--out", str(out)],
                       cwd=REPO, env=ENV, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert out.exists() and out.with_name("again.plan.summary.txt").exists()
    # It says where the time went, phase by phase.
    assert re.search(r"stages, [\d.]+ s: tracking [\d.]+ s, clustering and selection [\d.]+ s, "
                     r"(extra tracking [\d.]+ s, )?stages [\d.]+ s\)", p.stdout), p.stdout[-2000:]
    p = subprocess.run([sys.executable, "-m", "robotap.cli.plan", "show", str(out), "--demos",
                        str(root / "demos"), "--png", str(tmp_path / "png")],
                       cwd=REPO, env=ENV, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "servo" in p.stdout and "gripper" in p.stdout
    pngs = sorted((tmp_path / "png").glob("stage_*.png"))
    assert len(pngs) >= 2
    p = subprocess.run([sys.executable, "-m", "robotap.cli.plan", "show", str(tmp_path / "no.plan")],
                       cwd=REPO, env=ENV, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "no.plan" in p.stderr
