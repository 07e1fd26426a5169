"""Reading a config loads no simulator, JAX, OpenCV, Rerun or zenoh: a robot-side or
tracker-only process pays only for what it runs (checked in a fresh interpreter)."""

import json
import subprocess
import sys

HEAVY = ["mujoco", "jax", "jaxlib", "optax", "cv2", "rerun", "zenoh", "scipy"]


def test_importing_and_decoding_the_runtime_config_loads_nothing_heavy():
    code = (
        "import json, sys\n"
        "from robotap.config import RuntimeConfig\n"
        "from robotap.config_loader import load_config\n"
        "cfg = load_config('configs/sim_pick_place.toml', RuntimeConfig)\n"
        "hw = load_config('configs/franka_robotiq.toml', RuntimeConfig)\n"
        f"print(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []
