"""Tasks reset deterministically per seed; the scripted demonstrator solves each task."""

import numpy as np
import pytest

from robotap.sim.config import SimConfig
from robotap.sim.demonstrator import run_episode
from robotap.sim.physics import build_world
from robotap.sim.tasks import TASKS, make_task
from robotap.sim.tasks.base import wrap_angle


def _world(name: str):
    task = make_task(name)
    return task, build_world(SimConfig(task=name, camera_width=64, camera_height=48),
                             task.add_objects)


@pytest.mark.parametrize("name", sorted(TASKS))
def test_reset_is_deterministic_per_seed(name):
    task, ph = _world(name)
    task.reset(ph, 3)
    a = ph.qpos()
    ph.step(100)
    task.reset(ph, 3)
    b = ph.qpos()
    task.reset(ph, 4)
    c = ph.qpos()
    np.testing.assert_array_equal(a, b)
    assert np.max(np.abs(a - c)) > 0.01  # another seed moves the objects


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(TASKS))
def test_demonstrator_succeeds_on_19_of_20_seeds(name):
    task, ph = _world(name)
    results = [run_episode(ph, task, seed, record=False) for seed in range(20)]
    ok = sum(r.success for r in results)
    failed = {r.seed: r.score for r in results if not r.success}
    assert ok >= 19, f"{name}: {ok}/20 successes; failures {failed}"


def test_pick_place_score_is_placement_error_in_mm():
    task, ph = _world("pick_place")
    task.reset(ph, 0)
    pad = ph.body_position("pad")
    ph.set_free_body_pose("cube", pad + np.array([0.006, -0.008, 0.0225 + 0.002]), 0.0)
    ph.step(200)
    assert task.score(ph)["placement_error_mm"] == pytest.approx(10.0, abs=0.5)
    assert task.success(ph)
    ph.set_free_body_pose("cube", pad + np.array([0.03, 0.0, 0.0225 + 0.002]), 0.0)
    ph.step(200)
    assert not task.success(ph)


def test_episode_is_deterministic_and_style_varies_by_seed():
    task, ph = _world("stack")
    a = run_episode(ph, task, 5)
    b = run_episode(ph, task, 5)
    c = run_episode(ph, task, 6)
    assert len(a.steps) == len(b.steps)
    np.testing.assert_array_equal(a.steps[-1].qpos, b.steps[-1].qpos)
    np.testing.assert_array_equal([s.command for s in a.steps], [s.command for s in b.steps])
    speed = lambda r: max(np.linalg.norm(s.command[:3]) for s in r.steps)  # noqa: E731
    assert abs(speed(a) - speed(c)) > 0.005 or len(a.steps) != len(c.steps)
    # 10 Hz records, exactly 100 ms apart
    assert set(np.diff([s.t_ns for s in a.steps])) == {100_000_000}


@pytest.mark.parametrize(("name", "target", "held", "symmetry"), [
    ("pick_place", "pad", "cube", np.pi / 2),
    ("stack", "block_base", "block_top", np.pi / 2),
    ("insert", "fixture", None, None),  # a round peg: only the gripper's yaw matters
])
def test_demonstrator_releases_square_to_the_target(name, target, held, symmetry):
    # The paper's point selection needs the target to end where it ended in the other demos:
    # the release yaw is the target's, whatever yaw the grasp had (objects drawn +-45 deg).
    task, ph = _world(name)
    for seed in range(3):
        result = run_episode(ph, task, seed, record=False)
        assert result.success, result.score
        base = ph.body_yaw(target)
        gripper = wrap_angle(ph.ee_yaw() - base)
        assert abs(np.degrees(gripper)) < 2.0, (seed, np.degrees(gripper))
        if held is not None:
            placed = wrap_angle(ph.body_yaw(held) - base, symmetry)
            assert abs(np.degrees(placed)) < 5.0, (seed, np.degrees(placed))


def test_press_slide_tool_slides_on_the_boards_own_friction():
    # MuJoCo uses the larger of two geoms' frictions unless one has priority: the tool's
    # 0.8 (for the grasp) must not be what it slides on across the board.
    task, ph = _world("press_slide")
    task.reset(ph, 0)
    board = ph.body_position("board")
    ph.set_free_body_pose("tool", board + np.array([0.0, 0.0, 0.005 + 0.03 + 0.0005]), 0.0)
    ph.step(100)
    m, d = ph.model, ph.data
    tool, plate = m.body("tool").id, m.body("board").id
    frictions = [float(d.contact[i].friction[0]) for i in range(d.ncon)
                 if {int(m.geom_bodyid[d.contact[i].geom1]),
                     int(m.geom_bodyid[d.contact[i].geom2])} == {tool, plate}]
    assert frictions, "the tool does not rest on the board"
    assert frictions == pytest.approx([0.3] * len(frictions))


def test_press_slide_reports_where_the_gripped_tool_sat(monkeypatch):
    # The demonstrator grips the tool centred between the jaws, its centre 15 mm below the
    # TCP plus the ~2 mm the tool sags in the grip. The figures read the ground truth: a
    # script that grips 6 mm higher up the tool moves the depth by as much.
    from robotap.sim.tasks import press_slide

    task, ph = _world("press_slide")
    result = run_episode(ph, task, 0, record=False)
    assert result.success, result.score
    offset, depth = task.grip()
    assert abs(offset) < 0.5 and 15.0 < depth < 19.0, (offset, depth)
    assert result.score["grip_offset_mm"] == offset and result.score["grip_depth_mm"] == depth

    task.after_reset(ph)
    assert np.isnan(task.grip()).all()  # nothing measured before the tool touches the board
    # The script's grasp height is 15 mm below the tool's top (TOOL_HALF[2] read at run time).
    half = press_slide.TOOL_HALF
    monkeypatch.setattr(press_slide, "TOOL_HALF", (half[0], half[1], half[2] + 0.003))
    run_episode(ph, task, 0, record=False)
    higher_offset, higher_depth = task.grip()
    assert abs(higher_offset) < 0.5
    assert higher_depth - depth == pytest.approx(6.0, abs=1.0), (depth, higher_depth)
