"""One visual-servo controller step: point selection + J⊥ at p and g + both solves + gains +
clamp, on tracker-like input (128 points, some occluded, pixel noise). It runs every camera
frame on the robot (10 Hz in the paper) and must never be the bottleneck: target < 200 us.

    robotap-bench control [--points 128] [--iters 5000]

Each step is timed alone (perf_counter_ns) with the garbage collector off; the table shows the
headline 4-DoF bidirectional law and, for comparison, the ablation variants and the parts.
On a machine with other work running, p99 is dominated by the scheduler (a preempted step
lasts a timeslice), so the load average is printed with the table.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import time
from collections.abc import Callable

import numpy as np

from robotap.algorithms.jacobian import image_jacobian, normalize_points, orthogonalize_jacobian
from robotap.algorithms.limits import ControlLimits, clamp_velocity
from robotap.algorithms.point_cloud_camera import move_camera, project_points
from robotap.algorithms.point_selection import select_servo_points
from robotap.algorithms.servo import ServoLaw, ServoParams, servo_step, servo_velocity

SIZE = (480, 640)


def make_inputs(n: int, seed: int = 0):
    """Current and goal tracks of a random-depth cloud, with noise and 20 % occlusions."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.7, 1.3, n)
    pts = np.c_[rng.uniform(-0.3, 0.3, (n, 2)) * z[:, None], z]
    g, _ = project_points(pts, 400.0, SIZE)
    p, _ = project_points(move_camera(pts, np.array([0.05, -0.02, 0.1, 0.2]), 1.0), 400.0, SIZE)
    p = (p + rng.normal(0, 1.0, p.shape)).astype(np.float32)
    g = (g + rng.normal(0, 1.0, g.shape)).astype(np.float32)
    vis = rng.uniform(0.6, 1.0, n).astype(np.float32)
    vis[rng.random(n) < 0.2] = 0.05
    gvis = rng.uniform(0.6, 1.0, n).astype(np.float32)
    return p, vis, g, gvis


def time_us(fn: Callable[[], object], iters: int, warmup: int = 200) -> np.ndarray:
    for _ in range(warmup):
        fn()
    out = np.empty(iters)
    clock = time.perf_counter_ns
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for i in range(iters):
            t0 = clock()
            fn()
            out[i] = clock() - t0
    finally:
        if gc_was:
            gc.enable()
    return out / 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="robotap-bench control", description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=128, help="tracked points per step")
    ap.add_argument("--iters", type=int, default=5000, help="timed steps per row")
    args = ap.parse_args(argv)

    p, vis, g, gvis = make_inputs(args.points)
    limits = ControlLimits()
    prev = np.zeros(4)
    prev6 = np.zeros(6)

    def controller_step(params: ServoParams, previous: np.ndarray):
        def run():
            res = servo_velocity(p, vis, g, gvis, SIZE, params)
            return clamp_velocity(res.velocity, previous, 0.1, limits)
        return run

    full = ServoParams()
    sel = select_servo_points(p, vis, g, gvis, full.selection)
    p_uv = normalize_points(p[sel.mask], SIZE)
    g_uv = normalize_points(g[sel.mask], SIZE)
    velocity = servo_velocity(p, vis, g, gvis, SIZE, full).velocity

    rows: list[tuple[str, np.ndarray]] = [
        ("step: full (4-DoF bidirectional J⊥)", time_us(controller_step(full, prev), args.iters)),
        ("step: single-directional",
         time_us(controller_step(ServoParams(law=ServoLaw(bidirectional=False)), prev), args.iters)),
        ("step: no orthogonalisation",
         time_us(controller_step(ServoParams(law=ServoLaw(orthogonalize=False)), prev), args.iters)),
        ("step: 6-DoF", time_us(controller_step(ServoParams(law=ServoLaw(dof=6)), prev6), args.iters)),
        ("part: point selection",
         time_us(lambda: select_servo_points(p, vis, g, gvis, full.selection), args.iters)),
        ("part: J⊥ of p (and of g)",
         time_us(lambda: orthogonalize_jacobian(image_jacobian(p_uv, 4)), args.iters)),
        ("part: servo law (2 J⊥ + solves)", time_us(lambda: servo_step(p_uv, g_uv), args.iters)),
        ("part: clamp", time_us(lambda: clamp_velocity(velocity, prev, 0.1, limits), args.iters)),
    ]

    print(f"controller step, {args.points} points ({sel.count} used), {args.iters} timed steps each; "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} (p99 on a busy machine "
          "measures preemption, not the controller)")
    print(f"{'':40s} {'p50 us':>9s} {'p90 us':>9s} {'p99 us':>9s} {'mean us':>9s}")
    for name, t in rows:
        q50, q90, q99 = np.percentile(t, [50, 90, 99])
        print(f"{name:40s} {q50:9.1f} {q90:9.1f} {q99:9.1f} {t.mean():9.1f}")
    head = rows[0][1]
    print(json.dumps({
        "bench": "control",
        "points": args.points,
        "step_us_p50": round(float(np.percentile(head, 50)), 1),
        "step_us_p99": round(float(np.percentile(head, 99)), 1),
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
