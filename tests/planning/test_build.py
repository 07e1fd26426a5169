"""The plan builder on synthetic demos: stage order, force stages, disagreeing demos named,
the 128-point cap spread over query frames, features matching point ids."""

import numpy as np
import pytest

from robotap.arrays import pack, unpack
from robotap.demo_format import Demo, make_metadata
from robotap.motion_plan import ConstantMotionStage, ForceStage, GripperStage, ServoStage
from robotap.planning.build import PlanBuildError, PlanningSection, build_plan, plan_segments
from robotap.planning.dense_tracking import DenseTracks
from robotap.tracking.protocol import QueryFeatures

HZ = 10.0


def demo(events: list[tuple[int, str]], t: int = 120, press: tuple[int, int] | None = None,
         press_n: float = 1.5,
         seed: int = 0, size: int = 8) -> Demo:
    """Gripper open 1.0 / closed 0.5; moves down (camera +z) before a grasp, up after it."""
    rng = np.random.default_rng(seed)
    opening = np.ones(t)
    closed = False
    for frame, kind in events:
        closed = kind == "close"
        opening[frame:] = 0.5 if closed else 1.0
    vel = np.zeros((t, 6))
    vel[:, 0] = 0.05 + 0.01 * rng.standard_normal(t)  # always some motion to align on
    for frame, _ in events:  # lift straight up right after every gripper event
        vel[frame + 3:frame + 13, 2] = -0.1
    wrench = np.zeros((t, 6))
    if press:
        wrench[press[0]:press[1], 2] = press_n
    meta = make_metadata("synthetic", HZ, np.arange(t) * 100_000_000, np.zeros((t, 7)), vel,
                         opening, opening * 0.085, wrench)
    return Demo(meta, np.zeros((t, size, size, 3), np.uint8))


def dense(n: int, t: int, d: int) -> DenseTracks:
    queries = np.stack([np.zeros(n), np.arange(n) % t, np.zeros(n), np.zeros(n)], axis=1)
    feats = QueryFeatures("fake", "fp", n, {"id": pack(np.arange(n, dtype=np.int32)),
                                            "query": pack(np.zeros((n, 3), np.float32))})
    tracks = [np.tile(np.arange(n, dtype=np.float32)[:, None, None], (1, t, 2)) for _ in range(d)]
    return DenseTracks(queries, feats, tracks, [np.ones((n, t), np.float32) for _ in range(d)])


class FakeTracker:
    """Names the query each feature was made from: (t, y, x) and id -1."""

    name = "fake"

    def fingerprint(self):
        return "fp"

    def query_features(self, frames, queries):
        q = np.asarray(queries, np.float32)
        return QueryFeatures("fake", "fp", len(q), {"id": pack(np.full(len(q), -1, np.int32)),
                                                    "query": pack(q)})


def test_pick_and_place_gives_servo_grip_move_servo_grip_stages():
    demos = [demo([(40, "close"), (80, "open")], seed=i) for i in range(3)]
    names = ["a", "b", "c"]
    params = PlanningSection(resample_frames=20, min_points=4, stage_queries="dense")
    plan = build_plan(demos, names, dense(300, 120, 3), FakeTracker(), params,
                      lambda tr, vis, s: np.arange(240), "synthetic")  # 2 per query frame
    kinds = [type(st) for st in plan.stages]
    assert kinds[:4] == [ServoStage, GripperStage, ConstantMotionStage, ServoStage]
    assert plan.stages[1].action == "close" and plan.stages[4].action == "open"
    lift = plan.stages[2]
    assert lift.velocity[2] == pytest.approx(-0.1, abs=0.02) and 0.5 < lift.duration_s < 1.5
    seg = plan.stages[0].segment
    ids, tracks, vis = seg.arrays()
    assert tracks.shape == (3, 20, 128, 2) and len(ids) == 128  # capped at 128
    # The features of the kept points are exactly those points' features.
    np.testing.assert_array_equal(unpack(seg.features.arrays["id"]), ids)
    # Spread evenly over the query frames (0..119 here), not a random clump.
    frames = ids % 120
    assert frames.min() <= 2 and frames.max() >= 117
    quarters = np.histogram(frames, bins=4, range=(0, 120))[0]
    assert quarters.min() >= 0.75 * quarters.mean(), quarters
    assert plan.tracker_backend == "fake" and plan.tracker_fingerprint == "fp"


def test_a_contact_segment_becomes_a_force_stage_with_the_demos_force():
    demos = [demo([(30, "close")], t=150, press=(60, 110), seed=i) for i in range(2)]
    params = PlanningSection(resample_frames=20, min_points=4, max_force=2.0)
    segs = plan_segments(demos, ["a", "b"], params)
    assert segs.starts == [None, "grasp", "contact_start", "contact_end"]
    plan = build_plan(demos, ["a", "b"], dense(64, 150, 2), FakeTracker(), params,
                      lambda tr, vis, s: np.arange(32), "synthetic", segments=segs)
    [force] = [st for st in plan.stages if isinstance(st, ForceStage)]
    assert force.target_force_n == pytest.approx(1.5, abs=0.1) and force.name.startswith("press")


@pytest.mark.parametrize("mode,expected", [("paper", 1.5), ("demo_median", 4.0)])
def test_the_force_target_is_the_papers_unless_the_demos_median_is_asked_for(mode, expected):
    # Demos that pressed with 4 N: the paper holds 1.5 N whatever the demos did.
    demos = [demo([(30, "close")], t=150, press=(60, 110), press_n=4.0, seed=i) for i in range(2)]
    params = PlanningSection(resample_frames=20, min_points=4, max_force=2.0, force_target=mode)
    plan = build_plan(demos, ["a", "b"], dense(64, 150, 2), FakeTracker(), params,
                      lambda tr, vis, s: np.arange(32), "synthetic")
    [force] = [st for st in plan.stages if isinstance(st, ForceStage)]
    assert force.target_force_n == pytest.approx(expected, abs=0.05)


def test_demos_that_disagree_on_their_events_are_named():
    demos = [demo([(40, "close"), (80, "open")]), demo([(40, "close")]), demo([(40, "close"), (80, "open")])]
    with pytest.raises(PlanBuildError, match="b"):
        plan_segments(demos, ["a", "b", "c"], PlanningSection(resample_frames=20))


def test_a_demo_that_disagrees_is_left_out_while_enough_others_agree():
    from robotap.planning.build import agreeing_demos

    good = [(40, "close"), (80, "open")]
    demos = [demo(good, seed=i) for i in range(4)] + [demo([(40, "close")], seed=9)]
    names = ["a", "b", "c", "d", "odd"]
    kept, kept_names, left_out = agreeing_demos(demos, names, PlanningSection(
        resample_frames=20, min_demos=4))
    assert kept_names == ["a", "b", "c", "d"] and left_out == ["odd"]
    assert [d is demos[i] for i, d in enumerate(kept)] == [True] * 4
    plan_segments(kept, kept_names, PlanningSection(resample_frames=20))  # they agree
    # Asked for 5 agreeing demos, 4 are not enough: an error naming the odd one.
    with pytest.raises(PlanBuildError, match=r"odd.*planning.min_demos = 5"):
        agreeing_demos(demos, names, PlanningSection(resample_frames=20, min_demos=5))
    # All agreeing: nothing left out.
    assert agreeing_demos(demos[:4], names[:4], PlanningSection(resample_frames=20))[2] == []


def test_too_few_active_points_is_an_error_naming_the_stage():
    demos = [demo([(40, "close"), (80, "open")], seed=i) for i in range(2)]
    with pytest.raises(PlanBuildError, match=r"servo stage 0 \(reach 0\): only 3 active points"):
        build_plan(demos, ["a", "b"], dense(64, 120, 2), FakeTracker(),
                   PlanningSection(resample_frames=20, min_points=8),
                   lambda tr, vis, s: np.arange(3), "synthetic")


def test_dense_tracking_takes_a_bounded_tracker_s_points_in_chunks():
    from robotap.planning.dense_tracking import DenseTrackingParams, track_demos

    class Bounded:
        """Reports each point's id as its x; refuses more than 16 points at once."""
        name, max_queries = "bounded", 16

        def fingerprint(self):
            return "b"

        def query_features(self, frames, queries):
            n = len(queries)
            return QueryFeatures("bounded", "b", n, {"y": pack(queries[:, 1].astype(np.float32))})

        def set_queries(self, f):
            assert f.count <= 16
            self.ys = unpack(f.arrays["y"])

        def step(self, frame):
            return np.stack([self.ys, self.ys], 1), np.ones(len(self.ys), np.float32)

    demos = [demo([(10, "close")], t=20, seed=i) for i in range(2)]
    dense = track_demos(demos, Bounded(), DenseTrackingParams(points=40, query_frames=2, margin_px=0))
    for tracks in dense.tracks:
        assert tracks.shape == (40, 20, 2)
        # Every point came back from its own chunk, in the order of the queries.
        np.testing.assert_allclose(tracks[:, 0, 0], dense.queries[:, 2])


def test_stage_points_are_queried_where_their_segment_starts():
    # 304 px frames: the fake tracks of the 300 points, (i, i), all lie inside.
    demos = [demo([(40, "close"), (80, "open")], seed=i, size=304) for i in range(3)]
    params = PlanningSection(resample_frames=20, min_points=4)
    segments = plan_segments(demos, ["a", "b", "c"], params)
    plan = build_plan(demos, ["a", "b", "c"], dense(300, 120, 3), FakeTracker(), params,
                      lambda tr, vis, s: np.arange(240), "synthetic", segments=segments)
    servo = [st for st in plan.stages if isinstance(st, ServoStage)]
    assert len(servo) >= 2
    for k, stage in enumerate(servo):
        ids = unpack(stage.segment.point_ids)
        q = unpack(stage.segment.features.arrays["query"])
        assert (unpack(stage.segment.features.arrays["id"]) == -1).all()  # made anew
        # Every point is visible everywhere: the earliest frame of the first demo's segment,
        # at the point's tracked position there (the fake track of point i sits at (i, i)).
        start = round(float(segments.resampled[k][0][0]))
        np.testing.assert_array_equal(q[:, 0], start)
        np.testing.assert_array_equal(q[:, 1], ids)
        np.testing.assert_array_equal(q[:, 2], ids)


def test_final_queries_are_taken_where_each_segment_ends():
    demos = [demo([(40, "close"), (80, "open")], seed=i, size=304) for i in range(3)]
    segments = plan_segments(demos, ["a", "b", "c"], PlanningSection(resample_frames=20))
    tracks = dense(300, 120, 3)
    # Point 5 is hidden in the last frames of every demo but the second's, which sees it
    # until its segment's second-to-last resampled frame: it is queried there.
    first = segments.resampled[0]
    for d in range(3):
        end = round(float(first[d][-1]))
        tracks.visible[d][5, end - (3 if d != 1 else 0):end + 1] = 0.0
    before = round(float(first[1][-2]))
    tracks.visible[1][5, round(float(first[1][-1]))] = 0.0
    plans = {}
    for mode in ("none", "segment_end"):
        params = PlanningSection(resample_frames=20, min_points=4, final_queries=mode,
                                 clean_tracks=False)
        plans[mode] = build_plan(demos, ["a", "b", "c"], tracks, FakeTracker(), params,
                                 lambda tr, vis, s: np.arange(240), "synthetic",
                                 segments=segments)
    assert all(st.segment.final_features is None for st in plans["none"].stages
               if isinstance(st, ServoStage))
    servo = [st for st in plans["segment_end"].stages if isinstance(st, ServoStage)]
    for k, stage in enumerate(servo):
        ids = unpack(stage.segment.point_ids)
        q = unpack(stage.segment.final_features.arrays["query"])
        assert stage.segment.final_features.count == len(ids)
        # The latest frame of the first demo's segment, the point's tracked position there.
        end = round(float(segments.resampled[k][0][-1]))
        others = ids != 5
        np.testing.assert_array_equal(q[others, 0], end)
        np.testing.assert_array_equal(q[:, 1], ids)
        # The stage's own set stays the segment-start one.
        start = round(float(segments.resampled[k][0][0]))
        np.testing.assert_array_equal(unpack(stage.segment.features.arrays["query"])[:, 0], start)
    row = np.flatnonzero(unpack(servo[0].segment.point_ids) == 5)[0]
    assert unpack(servo[0].segment.final_features.arrays["query"])[row, 0] == before


def test_a_point_tracked_just_outside_the_image_is_queried_where_it_is_inside():
    # Tracker noise can put a visible point at the border a fraction of a pixel outside
    # the image; the query must come from a frame where its position is in the image.
    demos = [demo([(40, "close"), (80, "open")], seed=i, size=304) for i in range(3)]
    tracks = dense(300, 120, 3)
    tracks.tracks[0][7, :, 0] = -0.14  # point 7, every frame of demo 0, left of the image
    params = PlanningSection(resample_frames=20, min_points=4)
    segments = plan_segments(demos, ["a", "b", "c"], params)
    plan = build_plan(demos, ["a", "b", "c"], tracks, FakeTracker(), params,
                      lambda tr, vis, s: np.arange(240), "synthetic", segments=segments)
    stage = next(st for st in plan.stages if isinstance(st, ServoStage))
    ids = unpack(stage.segment.point_ids)
    q = unpack(stage.segment.features.arrays["query"])
    row = q[np.flatnonzero(ids == 7)[0]]
    assert row[2] == 7.0  # x from demo 1, not demo 0's -0.14
    assert (q[:, 2] >= 0).all()


def test_cluster_deletion_and_named_threshold_rows_are_settings():
    import msgspec

    from robotap.algorithms.plan_thresholds import PRESETS
    from robotap.planning.build import planning_settings
    from robotap.planning.selection import paper_selector  # noqa: F401 - resolves the names

    # K_fin: unset (no deletion) leaves the recorded settings as they were before it existed,
    # so older plans keep their digests; set, it is recorded and rebuilds them.
    assert "final_clusters" not in planning_settings(PlanningSection())
    assert planning_settings(PlanningSection(final_clusters=4))["final_clusters"] == 4
    # The rigid bank (an extension) likewise: off is left out, on is recorded.
    assert "rigid_bank_px" not in planning_settings(PlanningSection())
    assert planning_settings(PlanningSection(rigid_bank_px=5.0))["rigid_bank_px"] == 5.0
    assert "bank_from" not in planning_settings(PlanningSection())
    assert planning_settings(PlanningSection(bank_from="candidates"))["bank_from"] == "candidates"
    with pytest.raises(ValueError, match="final_clusters = 9 exceeds max_clusters = 6"):
        PlanningSection(final_clusters=9)
    with pytest.raises(msgspec.ValidationError):
        msgspec.convert({"final_clusters": 2}, PlanningSection)  # deletion needs K_fin >= 3
    named = msgspec.convert({"thresholds": "gluing"}, PlanningSection)
    assert PRESETS[named.thresholds].closest_k == 5
    with pytest.raises(msgspec.ValidationError, match="thresholds"):
        msgspec.convert({"thresholds": "lego"}, PlanningSection)


def test_the_selection_is_recorded_where_it_was_a_planning_setting():
    """`episodes.selection` moved out of `[planning]`; a sim plan records it (and the
    ground-truth visibility) at the places they had, so plans made before keep their digests
    and are not rebuilt, while a change of either is still seen as a stale plan."""
    import hashlib

    import msgspec

    from robotap.config import RuntimeConfig
    from robotap.planning.build import PAPER_SELECTION, planning_settings
    from robotap.sim.config import EpisodesSection
    from robotap.sim.evaluation.plan_inputs import selection_method

    sim = selection_method(RuntimeConfig())
    settings = planning_settings(PlanningSection(), sim)
    # The bytes the default settings encoded to while `selection` and `gt_min_visibility`
    # were `[planning]` fields (measured at ed700b0).
    assert hashlib.sha256(msgspec.msgpack.encode(settings)).hexdigest() == (
        "38269c4f4750ca9680480275cf423f42751880fd1357409f6fa4f3e687d8d64a")
    gt = selection_method(RuntimeConfig(episodes=EpisodesSection(selection="ground_truth",
                                                                 gt_min_visibility=0.4)))
    assert gt.name == "ground_truth" and gt.make is not None
    recorded = planning_settings(PlanningSection(), gt)
    assert (recorded["selection"], recorded["gt_min_visibility"]) == ("ground_truth", 0.4)
    assert recorded != settings
    # A robot's plan records its selection and nothing of the simulator's.
    robot = planning_settings(PlanningSection(), PAPER_SELECTION)
    assert robot["selection"] == "paper" and "gt_min_visibility" not in robot


def test_a_robot_config_cannot_ask_for_the_ground_truth_selection():
    from robotap.config import RuntimeConfig
    from robotap.drivers.hardware_config import HardwareConfig
    from robotap.planning.build import PAPER_SELECTION
    from robotap.sim.config import EpisodesSection
    from robotap.sim.evaluation.plan_inputs import selection_method

    robot = RuntimeConfig(devices=HardwareConfig())
    assert selection_method(robot) is PAPER_SELECTION
    with pytest.raises(ValueError, match="needs the simulator's ground truth"):
        selection_method(RuntimeConfig(devices=HardwareConfig(),
                                       episodes=EpisodesSection(selection="ground_truth")))
