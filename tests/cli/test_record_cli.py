"""`robotap-record --config <robot>_record.toml`, as a user runs it: the runtime opens the
devices and the recorder, keys arrive on stdin (a pipe here; a terminal in raw mode on a
robot), and a demo lands in the demo format. The devices are the simulated ones behind the
same protocols the hardware drivers implement; the shipped robot configs are checked to
decode with the same actors."""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from robotap.config import RuntimeConfig
from robotap.config_loader import load_config
from robotap.demo_format import list_demos, read_demo

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


@pytest.mark.parametrize("robot", ["franka_robotiq", "ur_robotiq"])
def test_the_shipped_robot_configs_record_and_run(robot):
    rec = load_config(REPO / f"configs/{robot}_record.toml", RuntimeConfig)
    run = load_config(REPO / f"configs/{robot}_run.toml", RuntimeConfig)
    from robotap.drivers.hardware_config import HardwareConfig
    assert isinstance(rec.devices, HardwareConfig) and isinstance(run.devices, HardwareConfig)
    assert "recorder" in rec.runtime.actors and "arm" not in rec.runtime.actors
    assert {"camera", "tracker", "sequencer", "servo", "arm"} <= set(run.runtime.actors)
    assert set(run.arm.watchdog.required_actors) == {"camera", "tracker", "sequencer",
                                                     "servo", "arm"}
    assert rec.recorder.out_dir == f"demos/{robot}" and run.plan.path == f"plans/{robot}.plan"


@pytest.mark.slow
def test_robotap_record_writes_a_demo_from_keys(tmp_path, teaching_config):
    cfg = teaching_config(tmp_path)
    p = subprocess.Popen([sys.executable, "-m", "robotap.cli.record", "--config", str(cfg)],
                         cwd=REPO, env=ENV, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    try:
        time.sleep(8.0)  # start-up: the world, the bus, the actors
        for key, wait in (("r", 2.0), ("g", 1.5), ("r", 1.0), ("q", 0.0)):
            p.stdin.write(key + "\n")
            p.stdin.flush()
            time.sleep(wait)
        out, _ = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, out[-3000:]
    [path] = list_demos(tmp_path / "demos")
    demo = read_demo(path)
    # About 3.5 s at 10 Hz between the two r's; the gripper closed on g.
    assert 20 <= demo.frames.shape[0] <= 60, demo.frames.shape
    assert demo.frames.shape[1:] == (120, 160, 3) and demo.metadata.source == "robot"
    assert demo.array("gripper_width")[-1] < demo.array("gripper_width")[0]
    assert "REC teach demo 0:" in out and "recorder done: 1 demos written" in out, out[-3000:]
