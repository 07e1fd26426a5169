"""The precision protocol's placements (robotap/sim/evaluation/precision.py): Near, Far and Rotated are
what the paper says they are relative to the demos; fixed placements reach the task; the
placement error is measured in the pad's frame; bias and spread are what the docs say."""

import itertools
import math
import runpy
from pathlib import Path

import numpy as np
import pytest

from robotap.sim.config import SimConfig
from robotap.sim.demonstrator import run_episode
from robotap.sim.evaluation.precision import (
    CONDITIONS,
    DEMO_PLACEMENTS,
    DEMOS_PER_PLACEMENT,
    demo_placement,
    min_distance_to_demos,
    placement_stats,
)
from robotap.sim.physics import build_world
from robotap.sim.tasks import make_task
from robotap.sim.tasks.base import SPAWN_HIGH, SPAWN_LOW, wrap_angle
from robotap.sim.tasks.pick_place import PAD_HALF, offset_in_pad_frame_mm

DEMO_PADS = np.array([p.pad_xy for p in DEMO_PLACEMENTS])
BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "precision.py"


def _inside_triangle(p, a, b, c) -> bool:
    def side(u, v, w):
        return (v[0] - u[0]) * (w[1] - u[1]) - (v[1] - u[1]) * (w[0] - u[0])
    s = [side(a, b, p), side(b, c, p), side(c, a, p)]
    return all(x > 0 for x in s) or all(x < 0 for x in s)


def test_six_demos_from_three_configurations():
    assert len(DEMO_PLACEMENTS) == 3 and DEMOS_PER_PLACEMENT == 2
    assert [demo_placement(k) for k in range(6)] == [DEMO_PLACEMENTS[k // 2] for k in range(6)]
    with pytest.raises(ValueError):
        demo_placement(6)
    # Three distinct configurations of the pad, all square to the table like the paper's.
    assert min(math.dist(a, b) for a, b in itertools.combinations(DEMO_PADS, 2)) > 0.08
    assert all(p.pad_yaw == 0.0 for p in DEMO_PLACEMENTS)


def test_near_lies_between_the_demo_pads():
    near = CONDITIONS["near"]
    assert _inside_triangle(near.pad_xy, *DEMO_PADS)
    # Between them, not on one: closer to its nearest demo than the demos are to each other,
    # yet clear of every demo pad by more than a pad's half-width.
    pairwise = min(math.dist(a, b) for a, b in itertools.combinations(DEMO_PADS, 2))
    assert PAD_HALF[0] < min_distance_to_demos(near.pad_xy) < pairwise
    assert near.pad_yaw == DEMO_PLACEMENTS[0].pad_yaw


def test_far_is_on_the_other_side_with_the_cube_beyond_the_pad():
    far = CONDITIONS["far"]
    # The demos' pads are all on the -x side of the table, Far's on the +x side, further from
    # every demo pad than the demo pads span.
    assert (DEMO_PADS[:, 0] < 0).all() and far.pad_xy[0] > 0
    span = max(math.dist(a, b) for a, b in itertools.combinations(DEMO_PADS, 2))
    assert min_distance_to_demos(far.pad_xy) > span
    # In every demo the cube starts on the +x side of the pad; in Far on the -x side.
    for p in DEMO_PLACEMENTS:
        assert p.cube_xy[0] - p.pad_xy[0] > 0.1
    assert far.cube_xy[0] - far.pad_xy[0] < -0.1


def test_rotated_is_turned_90_degrees_at_an_unseen_location():
    rot = CONDITIONS["rotated"]
    for p in DEMO_PLACEMENTS:
        assert abs(abs(wrap_angle(rot.pad_yaw - p.pad_yaw)) - math.pi / 2) < 1e-9
    assert min_distance_to_demos(rot.pad_xy) > PAD_HALF[0] + 0.02
    assert min_distance_to_demos(rot.pad_xy) > min_distance_to_demos(CONDITIONS["near"].pad_xy)


@pytest.mark.parametrize("name", [*CONDITIONS, "demo0", "demo1", "demo2"])
def test_placements_fit_the_table(name):
    pl = CONDITIONS.get(name) or DEMO_PLACEMENTS[int(name[-1])]
    lo, hi = SPAWN_LOW - 1e-9, SPAWN_HIGH + 1e-9
    for xy in (pl.pad_xy, pl.cube_xy):
        assert (np.asarray(xy) >= lo).all() and (np.asarray(xy) <= hi).all()
    # The cube's start, jitter included, keeps the open fingers (50 mm either side of the
    # cube's centre) clear of the pad (55 mm half-width) with a margin.
    assert math.dist(pl.pad_xy, pl.cube_xy) - math.sqrt(2) * pl.cube_jitter_m >= 0.12


def test_fixed_placement_sets_pad_and_varies_the_cube_by_seed():
    task = make_task("pick_place")
    ph = build_world(SimConfig(task="pick_place", camera_width=64, camera_height=48),
                     task.add_objects)
    rot = CONDITIONS["rotated"]
    task.placement = rot
    cubes = []
    for seed in (1, 2, 1):
        task.reset(ph, seed)
        np.testing.assert_allclose(ph.body_position("pad")[:2], rot.pad_xy, atol=1e-6)
        assert abs(wrap_angle(ph.body_yaw("pad") - rot.pad_yaw)) < 1e-6
        cube = ph.body_position("cube")[:2]
        assert np.abs(cube - rot.cube_xy).max() <= rot.cube_jitter_m + 1e-6
        for d in ("distractor_0", "distractor_1"):
            assert math.dist(ph.body_position(d)[:2], rot.pad_xy) >= 0.12 - 1e-9
            assert math.dist(ph.body_position(d)[:2], cube) >= 0.10 - 1e-9
        cubes.append(cube)
    np.testing.assert_array_equal(cubes[0], cubes[2])
    assert math.dist(cubes[0], cubes[1]) > 1e-4
    # The pad frame: 10 mm along world +x, pad turned +90 deg -> -10 mm along the pad's y.
    ph.set_free_body_pose("cube", np.array([rot.pad_xy[0] + 0.01, rot.pad_xy[1], 0.1]))
    import mujoco

    mujoco.mj_forward(ph.model, ph.data)
    x, y = task.placement_offset_mm(ph)
    assert abs(x) < 1e-6 and abs(y + 10.0) < 1e-6
    task.placement = None  # back to the seeded random layout
    task.reset(ph, 1)
    assert math.dist(ph.body_position("pad")[:2], rot.pad_xy) > 1e-3


def test_demonstrator_releases_square_to_the_pad():
    task = make_task("pick_place")
    ph = build_world(SimConfig(task="pick_place", camera_width=64, camera_height=48),
                     task.add_objects)
    task.placement = DEMO_PLACEMENTS[1]
    result = run_episode(ph, task, 3, record=False)
    assert result.success, result.score
    assert abs(wrap_angle(ph.ee_yaw() - ph.body_yaw("pad"), )) < math.radians(2)


def test_offset_and_stats():
    assert offset_in_pad_frame_mm([0.1, 0.2], [0.1, 0.19], 0.0) == pytest.approx((0.0, 10.0))
    assert offset_in_pad_frame_mm([0.0, 0.01], [0.0, 0.0], math.pi / 2) == pytest.approx(
        (10.0, 0.0))
    s = placement_stats(np.array([[1.0, -2.0], [3.0, -2.0], [2.0, 1.0], [2.0, -5.0]]))
    assert (s.n, s.mean_x, s.mean_y) == (4, 2.0, -2.0)
    assert s.std_x == pytest.approx(math.sqrt(2 / 3)) and s.std_y == pytest.approx(math.sqrt(6))
    assert s.bias == pytest.approx(math.sqrt(8))
    assert s.spread == pytest.approx(math.sqrt((2 / 3 + 6) / 2))
    assert placement_stats(np.zeros((0, 2))).n == 0


def test_bench_table_counts_only_placed_runs_and_draws_them():
    bench = runpy.run_path(str(BENCH), run_name="robotap_bench_test")
    results = {"demos": [{"x_mm": 1.0, "y_mm": 0.0}, {"x_mm": -1.0, "y_mm": 0.0}],
               "runs": {"near": [{"x_mm": 2.0, "y_mm": 2.0, "placed": True, "success": True},
                                 {"x_mm": 4.0, "y_mm": 2.0, "placed": True, "success": True},
                                 {"x_mm": 90.0, "y_mm": 9.0, "placed": False,
                                  "success": False},
                                 # resting on the table beside the pad passes the height test
                                 {"x_mm": 190.0, "y_mm": 4.0, "placed": True,
                                  "success": False}]}}
    stats = bench["condition_stats"](results)
    assert stats["near"].n == 2 and stats["near"].mean_x == pytest.approx(3.0)
    assert stats["demos"].bias == pytest.approx(0.0)
    png = bench["scatter_png"](results, "test", size=200)
    import cv2

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (200, 200, 3)
    # Near's colour is on the plot (its two placed runs).
    assert (np.abs(img.astype(int) - bench["COLOURS"]["near"]).sum(axis=-1) < 30).any()


def test_bench_reprints_an_earlier_results_file(tmp_path, capsys):
    import json

    bench = runpy.run_path(str(BENCH), run_name="robotap_bench_test")
    runs = [{"seed": 1000 + i, "x_mm": x, "y_mm": y, "placed": True, "success": True,
             "plan_outcome": "succeeded", "reason": ""}
            for i, (x, y) in enumerate([(1.0, 2.0), (3.0, 2.0), (2.0, 5.0)])]
    runs.append({"seed": 1003, "x_mm": 0.0, "y_mm": 0.0, "placed": False, "success": False,
                 "plan_outcome": "running", "reason": "duration 60 s reached"})
    saved = {"bench": "precision", "tracker": "oracle", "runs_per_condition": 4, "wall_s": 8.0,
             "demos": [{"x_mm": 0.0, "y_mm": 0.0}], "runs": {"near": runs}}
    path = tmp_path / "res.json"
    path.write_text(json.dumps(saved))
    png = tmp_path / "p.png"
    assert bench["main"](["--from-results", str(path), "--png", str(png)]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    last = json.loads(out[-1])
    assert (last["bench"], last["tracker"], last["runs"]) == ("precision", "oracle", 4)
    # mean (2, 3): bias sqrt(13); sd x 1, sd y sqrt(3): spread sqrt(2)
    assert last["near_bias_mm"] == pytest.approx(math.sqrt(13), abs=0.01)
    assert last["near_spread_mm"] == pytest.approx(math.sqrt(2), abs=0.01)
    assert last["far_bias_mm"] is None and last["success_rate"] == 0.75
    assert png.stat().st_size > 1000
    assert any(line.startswith("Near") and "3/4" in line for line in out)
