"""The scene supports visual servoing: from the home pose the wrist camera sees the task's
objects whole, and it always sees the fingertips."""

import numpy as np
import pytest

from robotap.sim import ground_truth
from robotap.sim.config import SimConfig
from robotap.sim.physics import build_world
from robotap.sim.tasks import TASKS, make_task

W, H = 640, 480


@pytest.mark.parametrize("name", sorted(TASKS))
def test_objects_in_view_from_home(name):
    task = make_task(name)
    ph = build_world(SimConfig(task=name, camera_width=160, camera_height=120), task.add_objects)
    m = ph.model
    for seed in range(20):
        task.reset(ph, seed)
        for body in task.tracked_bodies:
            b = m.body(body).id
            geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == b]
            # Corners of each geom's bounding box, in world coordinates.
            pts = []
            for g in geoms:
                c, r = ph.data.geom_xpos[g], ph.data.geom_xmat[g].reshape(3, 3)
                half = m.geom_aabb[g, 3:]
                for s in np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).T.reshape(-1, 3):
                    pts.append(c + r @ (m.geom_aabb[g, :3] + s * half))
            xy, z = ground_truth.project(ph, np.array(pts), W, H)
            assert np.all(z > 0.2), (name, seed, body)
            inside = (xy[:, 0] > 5) & (xy[:, 0] < W - 5) & (xy[:, 1] > 5) & (xy[:, 1] < H - 5)
            assert inside.all(), f"{name} seed {seed}: {body} leaves the home view: {xy}"


def test_camera_sees_fingertips_and_objects():
    task = make_task("pick_place")
    ph = build_world(SimConfig(camera_width=160, camera_height=120), task.add_objects)
    task.reset(ph, 0)
    seg = ph.render_segmentation(160, 120)
    frac = {b: float(np.mean(seg == ph.model.body(b).id))
            for b in ("finger_left", "finger_right", "cube", "pad")}
    assert all(f > 0.005 for f in frac.values()), frac
    # The fingertips (lowest 1 cm of each finger) project inside the image, in its lower part.
    tips = ph.data.xpos[[ph.model.body("finger_left").id, ph.model.body("finger_right").id]]
    tips = tips + np.array([[0.008, 0, -0.075], [-0.008, 0, -0.075]])
    xy, _ = ground_truth.project(ph, tips, W, H)
    assert np.all((xy[:, 1] > H / 2) & (xy[:, 1] < H)), xy
    assert xy[0, 0] < W / 2 < xy[1, 0]
