"""The MuJoCo simulator: world, robot, tasks, scripted demonstrator, ground truth, oracle.

How the pieces fit (MuJoCo never leaves this package; control code sees only the driver
protocols of robotap/drivers/protocols.py):

    from robotap.sim.config import SimConfig
    from robotap.drivers.sim import SimWorld

    world = SimWorld.create(SimConfig(task="pick_place", seed=3))  # physics + task + clock
    camera, arm = world.camera, world.arm                           # protocol devices
    gripper, ft = world.gripper, world.force_torque
    # run `world.clock.run()` as one task beside the actors: it steps the physics to each
    # sleeper's deadline, so the run is deterministic and faster than real time.
    world.task.success(world.physics), world.task.score(world.physics)

Lower level: `physics.build_world(config, task.add_objects)` -> `Physics`; `task.reset(physics,
seed)`; `demonstrator.run_episode(physics, task, seed, render=...)` -> `EpisodeResult`;
`demonstrator.episode_to_demo(result, physics)` -> `robotap.demo_format.Demo`;
`oracle.OracleTracker(physics)`; `ground_truth.track(physics, body_ids, local, w, h)`.

Importing this package picks a headless GL backend before MuJoCo is imported (MuJoCo reads
`MUJOCO_GL` once, at import): an explicit `MUJOCO_GL` wins; otherwise `egl` if libEGL is
present (works on Mesa llvmpipe), else `osmesa` if libOSMesa is, else `egl` and rendering
raises an error that says what to install. Import `robotap.sim` before `mujoco` in scripts.
"""

from __future__ import annotations

import ctypes.util
import os

GL_INSTALL_HINT = (
    "install a headless OpenGL: `apt-get install libegl1 libgl1` (EGL, preferred; Mesa "
    "llvmpipe works without a GPU) or `apt-get install libosmesa6` and set MUJOCO_GL=osmesa"
)


def choose_gl_backend() -> str:
    """The MUJOCO_GL value to use (see module doc); sets it if unset."""
    if "MUJOCO_GL" not in os.environ:
        if ctypes.util.find_library("EGL"):
            os.environ["MUJOCO_GL"] = "egl"
        elif ctypes.util.find_library("OSMesa"):
            os.environ["MUJOCO_GL"] = "osmesa"
        else:
            os.environ["MUJOCO_GL"] = "egl"
    return os.environ["MUJOCO_GL"]


choose_gl_backend()
