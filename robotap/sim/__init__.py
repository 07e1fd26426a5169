"""The MuJoCo simulator: world, robot, tasks, scripted demonstrator, ground truth, oracle.

Importing this package picks a headless GL backend (`MUJOCO_GL=egl` unless already set) before
MuJoCo is imported, so import `robotap.sim` before `mujoco` in scripts that render.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
