"""Simulator speed: physics steps per second, a 640x480 wrist render, and one 10 Hz control
step (100 ms of physics + one 640x480 frame), measured while the scripted demonstrator runs
pick_place (so contacts and grasps are part of the cost). Bar: control step < 20 ms.

    robotap-bench sim [--task pick_place] [--steps 30] [--robot gantry|panda]

With `--robot panda` the arm is the Franka Panda under joint-torque Cartesian impedance
(robotap/sim/panda.py): the physics step includes the controller, the render its link
meshes when in view. The JSON line names the robot.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import robotap.sim  # noqa: F401  (headless GL before mujoco)


def main(argv: list[str] | None = None) -> int:
    import numpy as np

    from robotap.sim.config import SimConfig
    from robotap.sim.demonstrator import Demonstrator, Style, script_for
    from robotap.sim.physics import build_world
    from robotap.sim.tasks import make_task

    p = argparse.ArgumentParser(prog="robotap-bench sim", description=__doc__.splitlines()[0])
    p.add_argument("--task", default="pick_place")
    p.add_argument("--steps", type=int, default=40, help="control steps to time")
    p.add_argument("--robot", choices=("gantry", "panda"), default="gantry")
    args = p.parse_args(argv)

    task = make_task(args.task)
    cfg = SimConfig(task=args.task, robot=args.robot)
    physics = build_world(cfg, task.add_objects)
    task.reset(physics, 0)
    rng = np.random.default_rng(0)
    actions = script_for(task, Demonstrator(physics, rng, Style.sample(rng)))
    physics.render()  # create the GL context outside the timings

    physics_ms, render_ms, control_ms = [], [], []
    for _ in range(args.steps):
        action = next(actions, None)
        if action is None:
            break
        physics.set_ee_velocity(action.velocity)
        physics.set_gripper_width(action.gripper_width)
        t0 = time.perf_counter()
        physics.step(physics.substeps)
        t1 = time.perf_counter()
        physics.render()
        t2 = time.perf_counter()
        physics_ms.append((t1 - t0) * 1e3)
        render_ms.append((t2 - t1) * 1e3)
        control_ms.append((t2 - t0) * 1e3)

    n = physics.substeps
    step_ms = statistics.median(physics_ms) / n
    figures = {
        "physics_steps_per_s": round(1e3 / step_ms, 1),
        "control_step_ms": round(statistics.median(control_ms), 2),
        "render_ms_640x480": round(statistics.median(render_ms), 2),
    }
    print(f"sim benchmark: {args.robot}, task {args.task}, timestep {cfg.timestep * 1e3:g} ms, "
          f"{n} physics steps per control step, {len(control_ms)} control steps, shadows off")
    print(f"{'':28}{'median':>10}{'p90':>10}")
    for name, xs in (("physics per control step ms", physics_ms),
                     ("render 640x480 ms", render_ms), ("control step ms", control_ms)):
        print(f"{name:28}{statistics.median(xs):10.2f}{np.percentile(xs, 90):10.2f}")
    print(f"{'physics steps per s':28}{figures['physics_steps_per_s']:10.0f}")
    print(f"{'real-time factor':28}{100.0 / figures['control_step_ms']:10.1f}x  (bar: >= 5x)")
    physics.close()
    print(json.dumps({"bench": "sim", "robot": args.robot, **figures}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
