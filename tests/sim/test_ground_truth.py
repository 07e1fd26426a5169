"""Ground-truth projection matches the pinhole model and the renderer; the oracle tracks
across episodes and reports occlusion."""

import numpy as np
import pytest

from robotap.sim import ground_truth
from robotap.sim.config import SimConfig
from robotap.sim.oracle import OracleConfig, OracleTracker
from robotap.sim.physics import build_world
from robotap.sim.tasks import make_task

W, H = 160, 120


@pytest.fixture(scope="module")
def world():
    task = make_task("pick_place")
    ph = build_world(SimConfig(camera_width=W, camera_height=H), task.add_objects)
    task.reset(ph, 0)
    return task, ph


def test_projection_matches_pinhole_and_render(world):
    task, ph = world
    cam, _ = ground_truth.camera_pose(ph)
    np.testing.assert_allclose(cam, [0, 0, 0.40], atol=2e-3)
    # Cube top centre at known world position: x right = world +x, y down = world -y.
    ph.set_free_body_pose("cube", np.array([0.05, -0.03, 0.0225]), 0.0)
    import mujoco
    mujoco.mj_forward(ph.model, ph.data)
    k = ph.intrinsics(W, H)
    xy, z = ground_truth.project(ph, np.array([[0.05, -0.03, 0.045]]), W, H)
    dz = cam[2] - 0.045
    assert z[0] == pytest.approx(dz, abs=1e-6)
    np.testing.assert_allclose(xy[0], [k.cx + k.fx * (0.05 - cam[0]) / dz,
                                       k.cy + k.fy * (0.03 + cam[1]) / dz], atol=1e-6)
    assert xy[0, 0] > W / 2 and xy[0, 1] > H / 2
    seg = ph.render_segmentation(W, H)
    depth = ph.render_depth(W, H)
    col, row = int(xy[0, 0]), int(xy[0, 1])
    assert seg[row, col] == ph.model.body("cube").id
    assert depth[row, col] == pytest.approx(dz, abs=2e-3)


def test_oracle_tracks_cross_episode_and_flips_to_occluded(world):
    task, ph = world
    import mujoco
    task.reset(ph, 1)
    frame = ph.render(W, H)
    oracle = OracleTracker(ph)
    oracle.register_frames(frame[None], ph.qpos()[None])
    cube = ph.body_position("cube")
    cube_top = cube + np.array([0, 0, 0.0225])
    xy, _ = ground_truth.project(ph, cube_top[None], W, H)
    feats = oracle.query_features(frame[None], np.array([[0, xy[0, 1], xy[0, 0]]]))
    assert feats.count == 1

    task.reset(ph, 2)  # another episode: the cube is elsewhere
    oracle.set_queries(feats)
    pts, vis = oracle.step(ph.render(W, H))
    want, _ = ground_truth.project(ph, (ph.body_position("cube") + [0, 0, 0.0225])[None], W, H)
    np.testing.assert_allclose(pts[0], want[0], atol=0.6)
    assert vis[0] == 1.0
    # An obstacle floating on the line of sight hides it.
    top = ph.body_position("cube") + [0, 0, 0.0225]
    cam, _ = ground_truth.camera_pose(ph)
    ph.set_free_body_pose("distractor_1", top + 0.3 * (cam - top), 0.0)
    mujoco.mj_forward(ph.model, ph.data)
    pts2, vis2 = oracle.step(ph.render(W, H))
    np.testing.assert_allclose(pts2[0], want[0], atol=0.6)
    assert vis2[0] == 0.0


def test_oracle_noise_and_dropout(world):
    task, ph = world
    task.reset(ph, 1)
    frame = ph.render(W, H)
    clean = OracleTracker(ph)
    clean.register_frames(frame[None], ph.qpos()[None])
    grid = np.stack(np.meshgrid(np.arange(20, 140, 10), np.arange(20, 100, 10)), -1).reshape(-1, 2)
    q = np.concatenate([np.zeros((len(grid), 1)), grid[:, ::-1] + 0.5], axis=1)
    feats = clean.query_features(frame[None], q)
    noisy = OracleTracker(ph, OracleConfig(noise_px=2.0, dropout_prob=0.5, seed=3))
    clean.set_queries(feats)
    noisy.set_queries(feats)
    p0, v0 = clean.step(frame)
    p1, v1 = noisy.step(frame)
    err = p1 - p0
    assert np.std(err) == pytest.approx(2.0, rel=0.25)
    assert 0.3 < v1.sum() / v0.sum() < 0.7
    with pytest.raises(ValueError, match="never registered"):
        clean.query_features(np.zeros((1, H, W, 3), np.uint8), q[:1])


def test_an_oracle_episode_s_noise_depends_on_its_seed_not_on_what_came_before(world):
    task, ph = world
    task.reset(ph, 1)
    frame = ph.render(W, H)
    grid = np.stack(np.meshgrid(np.arange(20, 140, 20), np.arange(20, 100, 20)), -1).reshape(-1, 2)
    q = np.concatenate([np.zeros((len(grid), 1)), grid[:, ::-1] + 0.5], axis=1)
    config = OracleConfig(noise_px=1.0, outlier_prob=0.1, dropout_prob=0.1, seed=3)

    def episode(tracker, seed, frames_before):
        tracker.register_frames(frame[None], ph.qpos()[None])
        tracker.set_queries(tracker.query_features(frame[None], q))
        for _ in range(frames_before):  # an earlier episode's frames
            tracker.step(frame)
        tracker.begin_episode(seed)
        return [tracker.step(frame) for _ in range(3)]

    first = episode(OracleTracker(ph, config), 7, 0)
    later = episode(OracleTracker(ph, config), 7, 5)
    other = episode(OracleTracker(ph, config), 8, 0)
    for (p0, v0), (p1, v1) in zip(first, later, strict=True):
        np.testing.assert_array_equal(p0, p1)
        np.testing.assert_array_equal(v0, v1)
    assert not np.array_equal(first[0][0], other[0][0])
