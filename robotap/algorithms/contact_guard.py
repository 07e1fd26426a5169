"""The contact guard (an extension; off in the paper, whose Franka protects itself with its
collision reflex): a servo command that would push the tool harder into a contact than the
guard allows loses its component along the contact force, and backs off from it.

A visual servo knows nothing of contact: blocked by the table or an object before its points
reach their goals, it keeps commanding the approach, and an impedance-controlled arm winds
its equilibrium into the obstacle until its collision reflex stops it (the simulated Panda,
stack: up to 60 N at the flange in half of the held-out episodes).
"""

from __future__ import annotations

import numpy as np


def guard_contact(twist: np.ndarray, force: np.ndarray, guard_n: float,
                  backoff_mps_per_n: float) -> tuple[np.ndarray, bool]:
    """The camera twist with the push into a contact above `guard_n` removed.

    twist: [4] (vx, vy, vz, wz) or [6] (vx, vy, vz, wx, wy, wz) m/s, rad/s, camera frame;
    force: [3] N, what the tool applies to the world through the F/T sensor, in the same axes
    (pressing down onto a table along the optical axis: +z); guard_n: N, 0 = off;
    backoff_mps_per_n: the retreat speed per newton above the guard, m/s/N.
    Returns (twist, guarded): below the guard the twist unchanged and False; above it the
    linear part minus its component along the force when that component pushes (> 0), minus
    backoff (|f| - guard) along the force, and True. Rotations are left as they are.
    """
    twist = np.asarray(twist, dtype=float)
    f = np.asarray(force, dtype=float)[:3]
    magnitude = float(np.linalg.norm(f))
    if guard_n <= 0 or not np.isfinite(magnitude) or magnitude <= guard_n:
        return twist, False
    u = f / magnitude
    v = twist[:3].copy()
    push = float(v @ u)
    if push > 0:
        v -= push * u
    v -= backoff_mps_per_n * (magnitude - guard_n) * u
    return np.concatenate([v, twist[3:]]), True
