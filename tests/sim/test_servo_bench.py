"""The servo benchmark (robotap/sim/evaluation/servo_bench): deterministic scene and dataset, and a closed
loop that a working controller wins and a sign-flipped one loses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotap.sim.evaluation.servo_bench import runner, trajectories
from robotap.sim.evaluation.servo_bench.scene import ServoScene
from robotap.sim.evaluation.servo_bench.trajectories import Trajectory, View
from robotap.sim.oracle import OracleConfig

SIZE = 256


@pytest.fixture(scope="module")
def scene():
    s = ServoScene(seed=5, num_objects=2, num_backgrounds=4)
    yield s
    s.close()


def test_scene_is_a_function_of_its_seed(scene):
    again = ServoScene(seed=5, num_objects=2, num_backgrounds=4)
    other = ServoScene(seed=6, num_objects=2, num_backgrounds=4)
    try:
        assert np.array_equal(scene.model.tex_data, again.model.tex_data)
        assert np.array_equal(scene.model.geom_size, again.model.geom_size)
        assert np.array_equal(scene.model.geom_pos, again.model.geom_pos)
        assert not np.array_equal(scene.model.tex_data, other.model.tex_data)
    finally:
        again.close()
        other.close()


def test_show_hides_every_other_object_and_background(scene):
    traj = trajectories.make_trajectory(0, num_backgrounds=4)
    pose = trajectories.demo_poses(traj, scene.object_centre(1))[-1]
    scene.set_camera_pose(pose)
    scene.show(1, 2)
    seg = scene.render_segmentation(SIZE, SIZE)
    seen = set(np.unique(seg).tolist())
    assert int(scene.object_body_ids[1]) in seen
    assert int(scene.object_body_ids[0]) not in seen
    colour_bg2 = scene.render(SIZE, SIZE).copy()
    scene.show(1, 3)
    colour_bg3 = scene.render(SIZE, SIZE)
    obj = seg == scene.object_body_ids[1]
    # Same object pixels, different background pixels.
    assert np.array_equal(colour_bg2[obj], colour_bg3[obj])
    assert np.mean(np.abs(colour_bg2[~obj].astype(int) - colour_bg3[~obj])) > 10


def test_dataset_is_reproducible_and_within_its_stated_ranges():
    assert trajectories.NUM_TRAJECTORIES >= 480
    assert len(set(trajectories.spread_indices(480))) == 480
    assert len({i // 24 for i in trajectories.spread_indices(20)}) == 20
    scales = []
    for i in trajectories.spread_indices(60):
        a = trajectories.make_trajectory(i)
        assert a == trajectories.make_trajectory(i)
        assert len(set(a.backgrounds)) == 3
        scales.append(max(a.start.distance, a.end.distance)
                      / min(a.start.distance, a.end.distance))
        poses = trajectories.demo_poses(a, np.zeros(3))
        for p in poses:  # look-down throughout: reachable by the 4-DoF command
            assert np.allclose(p.rotation[:, 2], [0, 0, -1])
        assert np.allclose(poses[0].position, trajectories.view_pose(a.start, np.zeros(3))[0])
        assert np.allclose(poses[-1].position, trajectories.view_pose(a.end, np.zeros(3))[0])
    assert max(scales) <= 5.0 + 1e-9
    assert max(scales) > 3.0


def test_demo_video_is_reproducible(scene):
    traj = trajectories.make_trajectory(3, num_backgrounds=4)
    poses = trajectories.demo_poses(traj, scene.object_centre(0))
    again = trajectories.demo_poses(traj, scene.object_centre(0))
    scene.show(0, traj.backgrounds[0])
    frames = []
    for p in (poses[0], again[0], poses[-1], again[-1]):
        scene.set_camera_pose(p)
        frames.append(scene.render(SIZE, SIZE).copy())
    assert np.array_equal(frames[0], frames[1])
    assert np.array_equal(frames[2], frames[3])
    assert not np.array_equal(frames[0], frames[2])


def test_integrate_camera_follows_the_action_frame_convention():
    pose = trajectories.view_pose(View(0.0, 0.0, 0.3, 0.4), np.zeros(3))
    away = runner.integrate_camera(pose, np.array([0.0, 0.0, 0.5, 0.0]), 0.1)
    # +z in the action frame moves the camera back along its optical axis, by 5 cm.
    assert away.position[2] == pytest.approx(pose.position[2] + 0.05)
    turned = runner.integrate_camera(pose, np.array([0.0, 0.0, 0.0, 1.0]), 0.1)
    dt, dr = runner.pose_error(turned, pose)
    assert dt == pytest.approx(0.0, abs=1e-12)
    assert dr == pytest.approx(math.degrees(0.1))
    tilted = runner.integrate_camera(pose, np.array([0, 0, 0, 0.5, 0, 0.0]), 0.1)
    assert runner.pose_error(tilted, pose)[1] == pytest.approx(math.degrees(0.05))


EASY = [
    Trajectory(0, 0, 0, (0, 1, 2), View(0.15, -0.1, 0.30, 0.3), View(-0.05, 0.05, 0.22, 0.0),
               20, 11),
    Trajectory(1, 1, 0, (1, 2, 3), View(-0.2, 0.1, 0.25, -0.4), View(0.1, 0.0, 0.18, -0.2),
               20, 12),
    Trajectory(2, 0, 1, (3, 0, 1), View(0.0, 0.2, 0.20, 0.5), View(0.0, -0.1, 0.26, 0.9),
               20, 13),
]


def _sign_flipped(controller: runner.Controller) -> runner.Controller:
    def broken(p, vis, g, gv, size):
        res = controller(p, vis, g, gv, size)
        return res._replace(velocity=-res.velocity)
    return broken


def test_full_controller_with_the_oracle_converges_and_a_flipped_one_does_not(scene):
    config = runner.BenchConfig(
        oracle=OracleConfig(noise_px=0.5, dropout_prob=0.05), num_points=64,
        max_steps_extra=60)
    good = runner.servo_controller(runner.VARIANTS["full"], config)
    bad = _sign_flipped(good)
    for traj in EASY:
        def factory(seed: int):
            return runner.make_tracker(config, scene, seed)

        data = runner.prepare_trajectory(scene, traj, config, factory)
        scene.show(traj.object_index, traj.backgrounds[2])
        won = runner.run_controller(scene, data, config, factory(1), good, "full")
        lost = runner.run_controller(scene, data, config, factory(1), bad, "flipped")
        assert won.success, won
        assert won.outcome == "converged"
        assert won.frames_followed == traj.frames
        assert won.translation_error_rel < 0.05 and won.rotation_error_deg < 2.0
        assert not lost.success, lost
        assert lost.frames_followed < traj.frames // 2


def test_goal_tracks_put_each_query_where_it_was_queried(scene):
    """Queries made on the query video (one background) are tracked in the demo (another
    background) along the same camera motion: a noise-free oracle finds each point at its
    query pixel in its query frame."""
    config = runner.BenchConfig(oracle=OracleConfig(), num_points=32)
    traj = EASY[0]
    queries = runner._sample_queries(scene, traj, trajectories.demo_poses(
        traj, scene.object_centre(traj.object_index)), config)
    data = runner.prepare_trajectory(
        scene, traj, config, lambda seed: runner.make_tracker(config, scene, seed))
    t = queries[:, 0].astype(int)
    at_query = data.goal_points[t, np.arange(len(t))]
    seen = data.goal_visibility[t, np.arange(len(t))] > 0.5
    assert seen.mean() > 0.9
    assert np.allclose(at_query[seen], queries[seen][:, [2, 1]], atol=0.75)
    assert data.goal_visibility[0].mean() > 0.6 and data.goal_visibility[-1].mean() > 0.6


def _ablation_main():
    import runpy
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "ablation.py"
    return runpy.run_path(str(path), run_name="ablation_test")["main"]


def test_ablation_command_prints_the_table_and_a_json_last_line(tmp_path, capsys):
    import json

    out = tmp_path / "res.json"
    rc = _ablation_main()(["--trajectories", "1", "--jobs", "1", "--out", str(out),
                           "--variants", "full,single_direction"])
    assert rc == 0
    lines = capsys.readouterr().out.strip().splitlines()
    last = json.loads(lines[-1])
    assert last["bench"] == "ablation" and last["n"] == 1 and last["tracker"] == "oracle"
    assert 0.0 <= last["full"] <= 1.0 and 0.0 <= last["single_direction"] <= 1.0
    assert any(line.startswith("Full RoboTAP") and "83.8 +- 1.7" in line for line in lines)
    saved = json.loads(out.read_text())
    assert [r["variant"] for r in saved["trajectories"][0]["runs"]] == ["full",
                                                                         "single_direction"]
    assert not list(tmp_path.glob(".*.tmp"))


def test_ablation_with_tapir_and_no_checkpoint_says_so(capsys, monkeypatch):
    monkeypatch.delenv("ROBOTAP_TAPIR_CHECKPOINT", raising=False)
    rc = _ablation_main()(["--trajectories", "1", "--tracker", "tapir", "--checkpoint", ""])
    assert rc == 2
    assert "checkpoint" in capsys.readouterr().err


@pytest.mark.parametrize("bad", ["1,2,3", "0.7,1,-5,5", "a,b,c,d"])
def test_ablation_rejects_bad_gains(bad, capsys):
    assert _ablation_main()(["--trajectories", "1", "--gains", bad]) == 2
    assert "--gains" in capsys.readouterr().err


def test_ablation_gains_reach_the_controller(tmp_path, capsys):
    import json

    out = tmp_path / "res.json"
    assert _ablation_main()(["--trajectories", "1", "--jobs", "1", "--out", str(out),
                             "--variants", "full", "--gains", "0.7,1,1,5"]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["gains"] == [0.7, 1.0, 1.0, 5.0]
    gains = json.loads(out.read_text())["config"]["gains"]
    assert (gains["translation"], gains["z"], gains["rotation"], gains["tilt"]) == (0.7, 1, 1, 5)


def test_image_range_scales_where_the_object_goes():
    from robotap.sim.evaluation.servo_bench.trajectories import IMAGE_HALF_RANGE, make_trajectory

    base = make_trajectory(7)
    assert make_trajectory(7, image_half_range=IMAGE_HALF_RANGE) == base
    wide = make_trajectory(7, image_half_range=0.6)
    k = 0.6 / IMAGE_HALF_RANGE
    for v0, v1 in ((base.start, wide.start), (base.end, wide.end)):
        assert (v1.a, v1.b) == pytest.approx((k * v0.a, k * v0.b))
        assert (v1.distance, v1.yaw) == (v0.distance, v0.yaw)
    with pytest.raises(ValueError):
        make_trajectory(7, image_half_range=0.8)


def test_rotation_about_an_offset_axis_keeps_that_axis_still():
    # A wrist camera 0.055 m from the flange axis: turning about that axis moves the camera
    # on a circle around it, so the axis' point (camera frame (0, r, 0)) stays put in the world.
    pose = trajectories.view_pose(View(0.1, -0.1, 0.3, 0.4), np.zeros(3))
    r = 0.055
    axis_world = pose.position + pose.rotation @ np.array([0.0, r, 0.0])
    turned = runner.integrate_camera(pose, np.array([0.0, 0.0, 0.0, 0.5]), 0.1,
                                     tool_point_m=(0.0, r, 0.0))
    after = turned.position + turned.rotation @ np.array([0.0, r, 0.0])
    # First order in the angle (0.05 rad): the axis moves by ~r * angle^2 / 2, not r * angle.
    assert np.linalg.norm(after - axis_world) < 0.1 * r * 0.05
    # The chord of a 0.05 rad turn on a circle of radius r.
    assert np.linalg.norm(turned.position - pose.position) == pytest.approx(
        2 * r * math.sin(0.025), rel=1e-9)
    assert runner.pose_error(turned, pose)[1] == pytest.approx(math.degrees(0.05))
    same = runner.integrate_camera(pose, np.array([0.0, 0.0, 0.0, 0.5]), 0.1)
    assert np.array_equal(same.position, pose.position)


def test_background_queries_sample_that_share_off_the_object(scene):
    traj = EASY[0]
    scene.show(traj.object_index, traj.backgrounds[1])  # as the query video is rendered
    poses = trajectories.demo_poses(traj, scene.object_centre(traj.object_index))
    body = scene.object_body_ids[traj.object_index]

    def on_object_share(config):
        q = runner._sample_queries(scene, traj, poses, config)
        hits = []
        for t, y, x in q:
            seg = scene.render_segmentation(256, 256, data=scene.scratch_data(
                scene.qpos_of(poses[int(t)])))
            hits.append(seg[int(y), int(x)] == body)
        return np.mean(hits), q

    share, plain = on_object_share(runner.BenchConfig(num_points=64))
    assert share == 1.0
    share, mixed = on_object_share(runner.BenchConfig(num_points=64, background_queries=0.5))
    assert 0.3 < share < 0.8  # half anywhere (some of those land on the object too)
    np.testing.assert_array_equal(mixed[:, 0], plain[:, 0])  # same query frames


def test_pitched_wrist_camera_keeps_the_views_and_moves_with_the_end_effector():
    pitch = 25.0
    target = np.array([0.02, -0.01, 0.03])
    view = View(0.2, -0.1, 0.3, 0.4)
    pose = trajectories.view_pose(view, target, pitch)
    # The object's centre still appears at (a, b), `distance` along the optical axis.
    in_cam = pose.rotation.T @ (target - pose.position)
    np.testing.assert_allclose(in_cam, 0.3 * np.array([0.2, -0.1, 1.0]), atol=1e-12)
    # The end effector looks straight down: its z (the camera's z pitched back) is world -z.
    ee_z = pose.rotation @ trajectories.mount_rotation(pitch).T @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(ee_z, [0.0, 0.0, -1.0], atol=1e-12)
    # Action +z: the end effector, and the camera with it, rises 5 cm; no turn.
    up = runner.integrate_camera(pose, np.array([0.0, 0.0, 0.5, 0.0]), 0.1,
                                 mount_pitch_deg=pitch)
    np.testing.assert_allclose(up.position - pose.position, [0.0, 0.0, 0.05], atol=1e-12)
    assert runner.pose_error(up, pose)[1] == pytest.approx(0.0, abs=1e-6)
    # Action rz about the end effector's origin 0.15 m ahead of the camera: that point stays,
    # the turn is about the world vertical, and the camera swings around it.
    tool = (0.0, 0.0, 0.15)
    turned = runner.integrate_camera(pose, np.array([0.0, 0.0, 0.0, 0.5]), 0.1,
                                     mount_pitch_deg=pitch, tool_point_m=tool)
    before = pose.position + pose.rotation @ np.array(tool)
    after = turned.position + turned.rotation @ np.array(tool)
    assert np.linalg.norm(after - before) < 1e-3 * 0.15
    rel = turned.rotation @ pose.rotation.T
    axis = np.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
    np.testing.assert_allclose(axis / np.linalg.norm(axis), [0.0, 0.0, 1.0], atol=1e-9)
    assert runner.pose_error(turned, pose)[1] == pytest.approx(math.degrees(0.05), rel=1e-6)
    # The camera is 0.15 sin(25 deg) from that vertical, so it moves that x 0.05 rad.
    radius = 0.15 * math.sin(math.radians(pitch))
    assert np.linalg.norm(turned.position - pose.position) == pytest.approx(radius * 0.05,
                                                                            rel=1e-3)


def test_reject_outliers_reaches_every_variant():
    rng = np.random.default_rng(5)
    p = np.array([128.0, 100.0]) + rng.normal(0.0, 15.0, (40, 2))
    g = p + np.array([4.0, -3.0])
    g[7] += np.array([120.0, 60.0])  # a full-confidence goal outlier
    vis = np.ones(40)
    for reject in (False, True):
        config = runner.BenchConfig(reject_outliers=reject)
        for name, law in runner.VARIANTS.items():
            res = runner.servo_controller(law, config)(p, vis, g, vis, (256, 256))
            assert res.selection.mask[7] == (not reject), name


@pytest.mark.parametrize("args, flag", [
    (["--tool-point", "0,0"], "--tool-point"),
    (["--tool-point", "x,0,0"], "--tool-point"),
    (["--mount-pitch", "75"], "--mount-pitch"),
    (["--damping", "-1"], "--damping"),
])
def test_ablation_rejects_bad_scene_options(args, flag, capsys):
    assert _ablation_main()(["--trajectories", "1", *args]) == 2
    assert flag in capsys.readouterr().err


def test_ablation_wrist_camera_options_reach_the_config(tmp_path, capsys):
    import json

    out = tmp_path / "res.json"
    assert _ablation_main()(["--trajectories", "1", "--jobs", "1", "--out", str(out),
                             "--variants", "full", "--mount-pitch", "25", "--tool-point",
                             "0,0,0.15", "--damping", "0.01", "--reject-outliers"]) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    last = json.loads(printed[-1])
    assert last["mount_pitch_deg"] == 25.0 and last["tool_point_m"] == [0.0, 0.0, 0.15]
    assert last["damping"] == 0.01 and last["reject_outliers"] is True
    assert any("camera pitched 25 deg" in line for line in printed)
    config = json.loads(out.read_text())["config"]
    assert config["mount_pitch_deg"] == 25.0 and config["reject_outliers"] is True


def test_tapir_workers_share_the_gpu_memory():
    main = _ablation_main()
    worker_environment = main.__globals__["worker_environment"]
    assert worker_environment("tapir", 4, {}) == {"XLA_PYTHON_CLIENT_MEM_FRACTION": "0.225"}
    assert worker_environment("tapir", 1, {}) == {}
    assert worker_environment("oracle", 4, {}) == {}
    assert worker_environment("tapir", 4, {"XLA_PYTHON_CLIENT_PREALLOCATE": "false"}) == {}
