"""Ground-truth active points (simulation only): the points on the body a stage moves.

A reference for the paper's selection: it uses what no real robot has, the body each query
point lies on (recovered from the demo's recorded simulator state). Servo stage s of a
pick-and-place moves the task's object into the gripper (s = 0) and then onto the target
(s = 1): the points that matter are on the object, then on the target (the first two of the
task's `tracked_bodies`).
"""

from __future__ import annotations

import numpy as np

from robotap.demo_format import Demo
from robotap.planning.config import Selector
from robotap.planning.dense_tracking import DenseTracks
from robotap.sim import ground_truth


def query_bodies(world, demos: list[Demo], dense: DenseTracks) -> np.ndarray:
    """[N] body id of every query point (-1 where the pixel sees nothing)."""
    physics = world.physics
    out = np.full(len(dense.queries), -1, np.int64)
    for d, demo in enumerate(demos):
        qpos = demo.array("sim_qpos")
        h, w = demo.frames.shape[1:3]
        sel = np.flatnonzero(dense.queries[:, 0] == d)
        for t in np.unique(dense.queries[sel, 1].astype(int)):
            rows = sel[dense.queries[sel, 1].astype(int) == t]
            data = physics.scratch_data(qpos[t])
            xy = dense.queries[rows][:, [3, 2]]
            try:  # one depth render for the whole frame
                out[rows] = ground_truth.unproject(physics, xy, w, h, data)[0]
            except ValueError:  # some pixel sees nothing: label the rest one by one
                for r, p in zip(rows, xy, strict=True):
                    try:
                        out[r] = int(ground_truth.unproject(physics, p[None], w, h, data)[0][0])
                    except ValueError:
                        out[r] = -1
    return out


def tracked_on_body(world, demos: list[Demo], dense: DenseTracks, frames: list[np.ndarray],
                    points: np.ndarray, bodies: list[int]) -> tuple[int, int]:
    """(on, seen): over the demos, how many of the `points` [M] are seen at their tracked
    position in demo frame `frames[d]` (one int per demo), and how many of those positions
    lie on one of `bodies` (body ids). Scores what a selection's tracks follow, not where its
    points were queried: a tracker whose patch holds an object's edge follows the object
    from a query on the table beside it."""
    physics = world.physics
    on = seen = 0
    for d, demo in enumerate(demos):
        t = int(frames[d])
        vis = dense.visible[d][points, t] > 0.5
        if not vis.any():
            continue
        h, w = demo.frames.shape[1:3]
        seg = physics.render_segmentation(w, h, data=physics.scratch_data(demo.array("sim_qpos")[t]))
        xy = np.floor(dense.tracks[d][points[vis], t]).astype(int)
        inside = (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
        ids = np.full(len(xy), -1)
        ids[inside] = seg[xy[inside, 1], xy[inside, 0]]
        seen += int(vis.sum())
        on += int(np.isin(ids, bodies).sum())
    return on, seen


def stage_body(world, s: int) -> str:
    """The body servo stage s moves: the task's object, then its target (every task lists
    them first in `tracked_bodies`), the target again for any later stage."""
    bodies = world.task.tracked_bodies[:2]
    return bodies[min(s, len(bodies) - 1)]


def stage_bodies(world, s: int) -> tuple[str, ...]:
    """The bodies whose points count as on-object for servo stage s when scoring a selection:
    `stage_body`, and from the third stage on (after the release, when the object rests on
    its target and the gripper backs away from both) the object too."""
    bodies = world.task.tracked_bodies[:2]
    return (stage_body(world, s),) if s < 2 else tuple(bodies)


def ground_truth_selector(world, demos: list[Demo], dense: DenseTracks,
                          min_visibility: float) -> Selector:
    """The body points of each stage's body (`stage_body`) visible in at least
    `min_visibility` of the segment's frames (`episodes.gt_min_visibility`)."""
    bodies = query_bodies(world, demos, dense)

    def select(tracks: np.ndarray, visible: np.ndarray, s: int) -> np.ndarray:
        # Points on the body, tracked for a good part of the segment (as the paper's second
        # pass saliency keeps them): far-away views need points queried far away.
        body = world.physics.model.body(stage_body(world, s)).id
        salient = (visible > 0.5).mean(axis=(0, 1)) >= min_visibility
        return np.flatnonzero((bodies == body) & salient)

    return select
