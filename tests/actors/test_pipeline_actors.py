import msgspec
import numpy as np
import pytest

from robotap import messages as m
from robotap import topics
from robotap.actors.base import ActorContext
from robotap.actors.devices import CameraActor, CameraActorConfig, GripperActor, GripperActorConfig
from robotap.actors.force import ForceActor
from robotap.actors.sequencer import SequencerActor, SequencerConfig
from robotap.actors.servo import ServoActor
from robotap.actors.tracker import TrackerActor
from robotap.algorithms.force_control import ForceParams
from robotap.algorithms.servo import ServoParams
from robotap.algorithms.stage_machine import StageMachineParams
from robotap.arrays import pack, unpack
from robotap.bus import FakeBus
from robotap.clock import FakeClock
from robotap.motion_plan import ServoStage, TrackerMismatchError

from .helpers import MS, FakeCamera, FakeGripper, ScriptedTracker, grid, plan, start, stop


def frame(seq: int, t_ns: int) -> m.CameraFrame:
    img = np.zeros((120, 160, 3), np.uint8)
    return m.CameraFrame.from_image(img, frame_seq=seq, capture_ns=t_ns, stamp_ns=t_ns)


async def test_camera_publishes_at_fps_and_counts_repeated_frames():
    bus, clock = FakeBus(), FakeClock()
    cam = FakeCamera(clock)
    actor = CameraActor("camera", ActorContext(bus, clock), cam, CameraActorConfig(fps=10))
    task = await start(actor)
    for _ in range(10):
        await clock.advance(100 * MS)
    await stop(task)
    frames = bus.sent(topics.CAMERA_FRAME)
    assert [f.frame_seq for f in frames] == list(range(10))
    assert [f.capture_ns for f in frames] == [k * 100 * MS for k in range(1, 11)]
    assert frames[0].image().shape == (120, 160, 3) and frames[0].wall_ns > 0


async def test_tracker_runs_the_selected_stage_on_the_newest_frame_only():
    bus, clock = FakeBus(), FakeClock()
    tracker = ScriptedTracker()
    tracker.offset[:] = (5, -3)
    actor = TrackerActor("tracker", ActorContext(bus, clock), tracker, plan(), in_thread=False)
    task = await start(actor)
    bus.publish(topics.CAMERA_FRAME, frame(0, 0))          # no query selected yet: skipped
    await clock.advance(0)
    bus.publish(topics.TRACKER_QUERY, m.QuerySelection(stamp_ns=0, stage=0))
    for seq in (1, 2, 3):                                     # burst: only the newest is tracked
        bus.publish(topics.CAMERA_FRAME, frame(seq, seq * 100 * MS))
    await clock.advance(0)
    await stop(task)
    [tracks] = bus.sent(topics.TRACKS)
    pts, vis, ids = tracks.arrays()
    assert tracks.frame_seq == 3 and tracks.capture_ns == 300 * MS and tracks.stage == 0
    np.testing.assert_allclose(pts, grid() + [5, -3])
    assert list(ids) == list(range(100, 116)) and tracker.set_calls == 1


async def test_a_new_query_generation_makes_the_tracker_find_the_same_stage_again():
    bus, clock = FakeBus(), FakeClock()
    tracker = ScriptedTracker()
    actor = TrackerActor("tracker", ActorContext(bus, clock), tracker, plan(), in_thread=False)
    task = await start(actor)
    for seq, generation in enumerate((0, 0, 1, 1, 2)):
        bus.publish(topics.TRACKER_QUERY, m.QuerySelection(stamp_ns=0, stage=0,
                                                           generation=generation))
        bus.publish(topics.CAMERA_FRAME, frame(seq, seq * 100 * MS))
        await clock.advance(0)
    await stop(task)
    # Set once for the stage, then once per new generation: 0, 1, 2.
    assert tracker.set_calls == 3 and len(bus.sent(topics.TRACKS)) == 5


async def test_the_final_query_set_is_run_when_the_sequencer_asks_for_it():
    from .helpers import features

    bus, clock = FakeBus(), FakeClock()
    tracker = ScriptedTracker()
    given = []
    tracker.n = 16
    tracker.set_queries = given.append
    base = plan()
    seg = base.stages[0].segment
    final = features(seg.features.count)  # another object than the stage's set
    with_final = msgspec.structs.replace(base, stages=[
        ServoStage(name="reach", segment=msgspec.structs.replace(seg, final_features=final)),
        *base.stages[1:]])
    actor = TrackerActor("tracker", ActorContext(bus, clock), tracker, with_final,
                         in_thread=False)
    task = await start(actor)
    for seq, queries in enumerate(("stage", "stage", "final", "final")):
        bus.publish(topics.TRACKER_QUERY, m.QuerySelection(stamp_ns=0, stage=0,
                                                           queries=queries))
        bus.publish(topics.CAMERA_FRAME, frame(seq, seq * 100 * MS))
        await clock.advance(0)
    await stop(task)
    # The stage's set, then its final set once: the same points' ids on every track.
    assert actor.dropped == {}, actor.dropped
    assert [f is final for f in given] == [False, True] and given[0] is seg.features
    assert [list(t.arrays()[2]) for t in bus.sent(topics.TRACKS)] == [list(range(100, 116))] * 4


async def test_a_final_query_set_the_plan_lacks_is_dropped_and_counted():
    bus, clock = FakeBus(), FakeClock()
    tracker = ScriptedTracker()
    actor = TrackerActor("tracker", ActorContext(bus, clock), tracker, plan(), in_thread=False)
    task = await start(actor)
    bus.publish(topics.TRACKER_QUERY, m.QuerySelection(stamp_ns=0, stage=0, queries="final"))
    bus.publish(topics.CAMERA_FRAME, frame(0, 0))
    await clock.advance(0)
    await stop(task)
    assert actor.dropped == {"query": 1} and tracker.set_calls == 0


def test_a_negative_query_generation_does_not_decode():
    raw = msgspec.msgpack.encode({"stamp_ns": 0, "stage": 0, "generation": -1})
    with pytest.raises(msgspec.ValidationError, match="generation"):
        msgspec.msgpack.decode(raw, type=m.QuerySelection)


async def test_tracker_holds_tracks_for_the_perception_latency_and_takes_the_newest_frame_after():
    bus, clock = FakeBus(), FakeClock()
    actor = TrackerActor("tracker", ActorContext(bus, clock), ScriptedTracker(), plan(),
                         in_thread=False, latency_s=0.25)
    task = await start(actor)
    bus.publish(topics.TRACKER_QUERY, m.QuerySelection(stamp_ns=0, stage=0))
    bus.publish(topics.CAMERA_FRAME, frame(0, 0))
    await clock.advance(240 * MS)
    assert bus.sent(topics.TRACKS) == []                      # still "computing"
    for seq in (1, 2):                                        # frames that come meanwhile
        bus.publish(topics.CAMERA_FRAME, frame(seq, seq * 100 * MS))
    await clock.advance(10 * MS)
    [first] = bus.sent(topics.TRACKS)
    assert first.frame_seq == 0 and first.stamp_ns == 250 * MS  # published at capture + 0.25 s
    await clock.advance(190 * MS)                             # frame 2 (t = 0.2 s) is next: 0.45 s
    assert len(bus.sent(topics.TRACKS)) == 1
    await clock.advance(10 * MS)
    await stop(task)
    assert [t.frame_seq for t in bus.sent(topics.TRACKS)] == [0, 2]
    assert bus.sent(topics.TRACKS)[1].stamp_ns == 450 * MS


@pytest.mark.parametrize("bad", [-0.1, float("inf"), float("nan"), "slow"])
def test_tracker_rejects_a_bad_latency(bad):
    bus, clock = FakeBus(), FakeClock()
    with pytest.raises(ValueError, match="latency_s"):
        TrackerActor("tracker", ActorContext(bus, clock), ScriptedTracker(), plan(), latency_s=bad)


def test_tracker_refuses_a_plan_made_with_another_tracker():
    bus, clock = FakeBus(), FakeClock()
    tracker = ScriptedTracker()
    tracker.fingerprint = lambda: "other"
    with pytest.raises(TrackerMismatchError):
        TrackerActor("tracker", ActorContext(bus, clock), tracker, plan())


def target(goal: np.ndarray, stage: int = 0, stamp: int = 0) -> m.ServoTarget:
    n = len(goal)
    return m.ServoTarget(stamp_ns=stamp, stage=stage, phase="final", goal=pack(goal.astype(np.float32)),
                         weight=pack(np.ones(n, np.float32)), point_ids=pack(np.arange(n, dtype=np.int32)))


def tracks(points: np.ndarray, stage: int = 0, t: int = 0) -> m.PointTracks:
    n = len(points)
    return m.PointTracks.build(points, np.ones(n), np.arange(n), stamp_ns=t, frame_seq=7,
                               capture_ns=t, stage=stage)


@pytest.mark.parametrize("shift,axis,sign", [((10, 0), 0, +1), ((0, -10), 1, -1)])
async def test_servo_moves_the_camera_towards_the_goal(shift, axis, sign):
    # Goal to the right of the points: the points must move right in the image, so the
    # camera moves left (-x); a goal above them (-y) makes the camera move down (+y).
    bus, clock = FakeBus(), FakeClock()
    actor = ServoActor("servo", ActorContext(bus, clock), ServoParams(), (120, 160))
    task = await start(actor)
    p = grid()
    bus.publish(topics.SERVO_TARGET, target(p + np.array(shift, np.float32)))
    bus.publish(topics.TRACKS, tracks(p, t=5 * MS))
    await clock.advance(0)
    await stop(task)
    [cmd] = bus.sent(topics.SERVO_COMMAND)
    assert cmd.reason == "servo" and cmd.capture_ns == 5 * MS and cmd.frame_seq == 7
    twist = np.array(cmd.twist)
    assert np.sign(twist[axis]) == -sign and abs(twist[axis]) > 1e-3
    assert abs(twist[1 - axis]) < 0.1 * abs(twist[axis])


async def test_servo_gives_zero_when_tracks_and_target_disagree_and_relays_plan_motion():
    bus, clock = FakeBus(), FakeClock()
    actor = ServoActor("servo", ActorContext(bus, clock), ServoParams(), (120, 160))
    task = await start(actor)
    bus.publish(topics.SERVO_TARGET, target(grid(), stage=2, stamp=1))
    bus.publish(topics.TRACKS, tracks(grid(), stage=0, t=2))
    await clock.advance(0)
    bus.publish(topics.MOTION_COMMAND, m.VelocityCommand(stamp_ns=3, twist=[0, 0, -0.05, 0],
                                                         reason="plan: constant_motion lift"))
    await clock.advance(0)
    await stop(task)
    first, second = bus.sent(topics.SERVO_COMMAND)
    assert first.twist == [0, 0, 0, 0] and "stage 0" in first.reason and "stage 2" in first.reason
    assert second.twist == [0, 0, -0.05, 0] and second.reason == "plan: constant_motion lift"


async def test_servo_contact_guard_cuts_the_push_into_a_contact():
    # Goal points spread wider than the tracks: the law zooms in (+z, towards the table).
    bus, clock = FakeBus(), FakeClock()
    actor = ServoActor("servo", ActorContext(bus, clock), ServoParams(contact_guard_n=10.0),
                       (120, 160))
    task = await start(actor)
    p = grid()
    goal = (p - p.mean(0)) * 1.5 + p.mean(0)
    bus.publish(topics.SERVO_TARGET, target(goal))
    bus.publish(topics.TRACKS, tracks(p, t=1))
    await clock.advance(0)
    bus.publish(topics.WRENCH, m.Wrench(stamp_ns=2, force=[0, 0, 25.0], torque=[0, 0, 0]))
    await clock.advance(0)
    bus.publish(topics.TRACKS, tracks(p, t=3))
    await clock.advance(0)
    await stop(task)
    free, pressed = bus.sent(topics.SERVO_COMMAND)
    assert free.twist[2] > 1e-3 and free.reason == "servo"
    assert pressed.twist[2] == pytest.approx(-0.002 * 15.0)  # backing off, not descending
    assert "contact guard (25.0 N)" in pressed.reason and actor.guarded == 1


@pytest.mark.parametrize("follow,arm_share", [(False, None), (True, None), (True, 0.2)])
async def test_servo_holds_the_rotation_of_points_that_do_not_turn_with_it(follow, arm_share):
    # The goal is the pattern turned 0.3 rad: the law turns the camera. Points that stay put
    # (a round object's rim under a point tracker) get the rotation held once 0.05 rad were
    # commanded; points that turn as commanded (image rotation = the action's rz) never do.
    from robotap.algorithms.rotation_watch import RotationWatchParams
    bus, clock = FakeBus(), FakeClock()
    params = ServoParams(rotation_watch=RotationWatchParams(after_rad=0.05, min_ratio=0.3))
    actor = ServoActor("servo", ActorContext(bus, clock), params, (120, 160))
    task = await start(actor)
    p = grid().astype(np.float64)
    centre = p.mean(axis=0)

    def turn(points, angle):
        c, s = np.cos(angle), np.sin(angle)
        return (points - centre) @ np.array([[c, s], [-s, c]]) + centre

    bus.publish(topics.SERVO_TARGET, target(turn(p, 0.3)))
    for k in range(40):
        bus.publish(topics.TRACKS, tracks(p, t=(k + 1) * 100 * MS))
        await clock.advance(0)
        action_rz = -bus.sent(topics.SERVO_COMMAND)[-1].twist[3]
        if arm_share is not None:
            # The arm's limits let a fifth of it through: the points turn by what the arm
            # was sent, which the watch reads back (judged by the servo's own command they
            # would have followed a fifth and been held).
            twist = list(bus.sent(topics.SERVO_COMMAND)[-1].twist)
            twist[3] *= arm_share
            action_rz *= arm_share
            bus.publish(topics.ARM_COMMAND, m.VelocityCommand(stamp_ns=k, twist=twist))
        if follow:
            p = turn(p, action_rz * 0.1)
    await stop(task)
    sent = bus.sent(topics.SERVO_COMMAND)
    assert abs(sent[0].twist[3]) > 0.05 and sent[0].reason == "servo"
    if follow:
        assert actor.rotation.windows >= 1 and not actor.rotation.held
        assert actor.rotation.ratio() == pytest.approx(1.0, abs=0.1)
        assert all(abs(c.twist[3]) > 0.0 for c in sent)
    else:
        first_held = next(i for i, c in enumerate(sent) if "rotation held" in c.reason)
        assert 3 <= first_held <= 5 and actor.rotation.held
        assert all(c.twist[3] == 0.0 for c in sent[first_held:])
        # The other axes are what the law gives (the same points every frame): untouched.
        assert all(c.twist[:3] == sent[0].twist[:3] for c in sent)


@pytest.mark.parametrize("exclude", [True, False])
async def test_the_rotation_watch_leaves_out_points_that_ride_with_the_camera(exclude):
    # After a grasp most of a stage's points can be on the held object, which keeps its image
    # place; the rest (the scene) turn as commanded. Judged on all of them the pattern follows
    # about a fifth and would be held; leaving the still ones out, it follows fully.
    from robotap.algorithms.rotation_watch import RotationWatchParams
    bus, clock = FakeBus(), FakeClock()
    watch = RotationWatchParams(after_rad=0.05, min_ratio=0.3, still_after_px=1.0,
                                still_fraction=0.2 if exclude else 0.0)
    actor = ServoActor("servo", ActorContext(bus, clock), ServoParams(rotation_watch=watch),
                       (120, 160))
    task = await start(actor)
    scene = grid(r=25).astype(np.float64)
    # A large object near the lens at the image's bottom, 36 points.
    held = np.array([[x, y] for x in np.linspace(10, 150, 9) for y in (95, 102, 109, 116)])
    centre = scene.mean(axis=0)

    def turn(points, angle):
        c, s = np.cos(angle), np.sin(angle)
        return (points - centre) @ np.array([[c, s], [-s, c]]) + centre

    goal = np.concatenate([turn(scene, 0.6), held])
    bus.publish(topics.SERVO_TARGET, target(goal))
    for k in range(25):
        bus.publish(topics.TRACKS, tracks(np.concatenate([scene, held]), t=(k + 1) * 100 * MS))
        await clock.advance(0)
        scene = turn(scene, -bus.sent(topics.SERVO_COMMAND)[-1].twist[3] * 0.1)
    await stop(task)
    assert actor.rotation.commanded_rad > 0.05
    assert actor.rotation.held is not exclude


async def test_force_actor_presses_when_below_target_and_only_in_force_phases():
    bus, clock = FakeBus(), FakeClock()
    actor = ForceActor("force", ActorContext(bus, clock), ForceParams())
    task = await start(actor)
    wrench = lambda fz: m.Wrench(stamp_ns=0, force=[0, 0, fz], torque=[0, 0, 0])  # noqa: E731
    bus.publish(topics.WRENCH, wrench(0.0))                   # no force phase: nothing
    await clock.advance(0)
    bus.publish(topics.FORCE_PHASE, m.ForcePhase(stamp_ns=0, active=True, target_n=1.5, stage=3))
    bus.publish(topics.WRENCH, wrench(0.5))                   # too light: press (+z camera)
    await clock.advance(0)
    bus.publish(topics.WRENCH, wrench(1.6))                   # within 0.3 N
    await clock.advance(0)
    bus.publish(topics.FORCE_PHASE, m.ForcePhase(stamp_ns=1, active=False))
    bus.publish(topics.WRENCH, wrench(1.6))
    await clock.advance(0)
    await stop(task)
    light, ok, off = bus.sent(topics.FORCE_COMMAND)
    assert light.active and light.vz > 0 and not light.within_tolerance and light.stage == 3
    assert light.vz == pytest.approx(0.005 * 1.0)            # gain 0.005 m/s/N x 1 N error
    assert ok.within_tolerance and ok.vz < 0 and abs(ok.vz) < abs(light.vz)
    assert not off.active


async def test_gripper_actor_executes_commands_and_reports_motion():
    bus, clock = FakeBus(), FakeClock()
    grip = FakeGripper()
    actor = GripperActor("gripper", ActorContext(bus, clock), grip, GripperActorConfig(rate_hz=10))
    task = await start(actor)
    bus.publish(topics.GRIPPER_COMMAND, m.GripperCommand(stamp_ns=0, action="width", width_m=0.06))
    for _ in range(8):
        await clock.advance(100 * MS)
    await stop(task)
    states = bus.sent(topics.GRIPPER_STATE)
    assert grip.target == 0.06
    assert states[1].moving and states[-1].width_m == pytest.approx(0.06)
    assert not states[-1].moving and states[-1].opening == pytest.approx(0.06 / 0.085)


async def test_sequencer_selects_queries_targets_the_plan_then_commands_the_gripper():
    bus, clock = FakeBus(), FakeClock(start_ns=1_000 * MS)
    params = StageMachineParams()
    actor = SequencerActor("sequencer", ActorContext(bus, clock), plan(), params,
                           SequencerConfig(period_s=0.1))
    task = await start(actor)
    assert bus.sent(topics.TRACKER_QUERY)[0].stage == 0
    # Points far from the goal, then on it: the servo stage must finish and the gripper
    # stage start.
    for k in range(60):
        offset = 20.0 if k < 3 else 0.0
        bus.publish(topics.TRACKS, tracks(grid() + offset, t=clock.now_ns()))
        bus.publish(topics.GRIPPER_STATE, m.GripperState(stamp_ns=clock.now_ns(), width_m=0.085,
                                                         opening=1.0, moving=False))
        await clock.advance(100 * MS)
        if bus.sent(topics.GRIPPER_COMMAND):
            break
    targets = bus.sent(topics.SERVO_TARGET)
    assert targets and targets[0].stage == 0
    np.testing.assert_allclose(unpack(targets[-1].goal), grid(), atol=1e-4)
    [grip] = bus.sent(topics.GRIPPER_COMMAND)
    assert grip.action == "width" and grip.width_m == pytest.approx(0.02) and grip.stage == 1
    statuses = bus.sent(topics.STAGE_STATUS)
    assert statuses[0].kind == "servo" and statuses[-1].kind == "gripper"
    # While the gripper moves the plan holds the arm still (an open-loop zero).
    for _ in range(3):
        await clock.advance(100 * MS)
    motion = bus.sent(topics.MOTION_COMMAND)
    assert motion and motion[-1].twist == [0.0, 0.0, 0.0, 0.0]
    await stop(task)


async def test_sequencer_times_out_without_tracks_and_reports_failure():
    bus, clock = FakeBus(), FakeClock()
    p = plan(with_gripper=False)
    params = StageMachineParams(timeouts=StageMachineParams().timeouts.__class__(servo_s=1.0))
    actor = SequencerActor("sequencer", ActorContext(bus, clock), p, params, SequencerConfig())
    task = await start(actor)
    for _ in range(15):
        await clock.advance(100 * MS)
    assert task.done()
    last = bus.sent(topics.STAGE_STATUS)[-1]
    assert last.outcome == "failed" and "timed out" in last.reason
    assert actor.failed


async def test_sequencer_fails_the_run_when_the_tracker_goes_silent():
    bus, clock = FakeBus(), FakeClock()
    actor = SequencerActor("sequencer", ActorContext(bus, clock), plan(), StageMachineParams(),
                           SequencerConfig(tracks_timeout_s=1.0))
    task = await start(actor)
    for _ in range(3):
        bus.publish(topics.TRACKS, tracks(grid() + 20.0, t=clock.now_ns()))
        await clock.advance(100 * MS)
    for _ in range(12):  # the tracker died
        await clock.advance(100 * MS)
    assert task.done() and actor.failed
    last = bus.sent(topics.STAGE_STATUS)[-1]
    assert last.outcome == "failed" and "tracker silent" in last.reason


async def test_tracker_drops_queries_and_frames_that_do_not_fit_its_plan():
    bus, clock = FakeBus(), FakeClock()
    actor = TrackerActor("tracker", ActorContext(bus, clock), ScriptedTracker(), plan(),
                         in_thread=False)
    task = await start(actor)
    for stage in (99, 1):  # not in the plan; a gripper stage
        bus.publish(topics.TRACKER_QUERY, m.QuerySelection(stamp_ns=0, stage=stage))
        bus.publish(topics.CAMERA_FRAME, frame(stage, 0))
        await clock.advance(0)
    bus.publish(topics.TRACKER_QUERY, m.QuerySelection(stamp_ns=0, stage=0))
    big = m.CameraFrame.from_image(np.zeros((240, 320, 3), np.uint8), frame_seq=5,
                                   capture_ns=0, stamp_ns=0)
    bus.publish(topics.CAMERA_FRAME, big)
    await clock.advance(0)
    bus.publish(topics.CAMERA_FRAME, frame(6, 0))
    await clock.advance(0)
    await stop(task)
    assert actor.dropped == {"query": 2, "frame": 1}
    assert [t.frame_seq for t in bus.sent(topics.TRACKS)] == [6]


async def test_sequencer_drops_tracks_that_do_not_fit_its_plan_and_keeps_running():
    bus, clock = FakeBus(), FakeClock(start_ns=1_000 * MS)
    actor = SequencerActor("sequencer", ActorContext(bus, clock), plan(), StageMachineParams(),
                           SequencerConfig(period_s=0.1))
    task = await start(actor)
    forged = [m.PointTracks.build(np.zeros((3, 2)), np.ones(3), np.arange(3), stamp_ns=0,
                                  frame_seq=0, capture_ns=clock.now_ns(), stage=0),   # 3 of 16
              m.PointTracks.build(grid(), np.ones(16), np.arange(16), stamp_ns=0,
                                  frame_seq=0, capture_ns=clock.now_ns(), stage=7)]   # no stage 7
    for msg in forged:
        bus.publish(topics.TRACKS, msg)
        await clock.advance(10 * MS)
    bus.publish(topics.TRACKS, tracks(grid(), t=clock.now_ns()))
    await clock.advance(10 * MS)
    assert not task.done() and actor.tracks_dropped == 2 and actor.outcome == "running"
    await stop(task)


def test_the_sensor_is_tared_after_a_grasp_and_its_lift():
    from robotap.actors.sequencer import tare_stages
    from robotap.motion_plan import ConstantMotionStage, GripperStage

    p = plan()  # reach, grasp (close)
    seg = p.stages[0].segment
    lift = ConstantMotionStage(name="lift", velocity=[0, 0, -0.05, 0], duration_s=1.0)
    stages = [p.stages[0], p.stages[1], lift, ServoStage(name="place", segment=seg),
              GripperStage(name="release", action="open", target_width_m=0.08)]
    assert tare_stages(msgspec.structs.replace(p, stages=stages)) == {3}
    assert tare_stages(p) == set()  # nothing after the close


async def test_ft_actor_tares_when_asked():
    from robotap.actors.devices import ForceTorqueActor, ForceTorqueActorConfig

    class Sensor:
        def __init__(self):
            self.zeros = 0

        async def zero(self):
            self.zeros += 1

        async def read(self):
            return np.zeros(6), 0

    bus, clock = FakeBus(), FakeClock()
    sensor = Sensor()
    actor = ForceTorqueActor("ft", ActorContext(bus, clock), sensor, ForceTorqueActorConfig())
    task = await start(actor)
    await clock.advance(100 * MS)
    assert sensor.zeros == 1                      # at start
    bus.publish(topics.FT_TARE, m.TareRequest(stamp_ns=0, stage=3))
    await clock.advance(100 * MS)
    await stop(task)
    assert sensor.zeros == 2 and actor.tares == 1


@pytest.mark.parametrize("scene_moves,watch_on", [(False, True), (True, True), (False, False)])
async def test_sequencer_leaves_out_points_that_ride_with_the_camera(scene_moves, watch_on):
    # The arm is sent 0.1 m/s sideways; the tracked points, 40 px from their goals, either
    # stay put in the image (they ride with the camera: the watch must occlude them and zero
    # their servo weights) or move as scene points do (left alone). Off: the paper's.
    from robotap.algorithms.ride_watch import RideWatchParams
    bus, clock = FakeBus(), FakeClock(start_ns=1_000 * MS)
    params = StageMachineParams(ride_watch=RideWatchParams(after_m=0.03 if watch_on else 0.0))
    actor = SequencerActor("sequencer", ActorContext(bus, clock), plan(), params,
                           SequencerConfig(period_s=0.1))
    task = await start(actor)
    for k in range(12):
        bus.publish(topics.ARM_COMMAND, m.VelocityCommand(
            stamp_ns=clock.now_ns(), source="arm", twist=[0.1, 0.0, 0.0, 0.0], frame="camera"))
        shift = 40.0 + (3.0 * k if scene_moves else 0.0)
        bus.publish(topics.TRACKS, tracks(grid() + shift, t=clock.now_ns()))
        await clock.advance(100 * MS)
    await stop(task)
    riding = watch_on and not scene_moves
    assert actor.riders_found == (16 if riding else 0)
    weights = unpack(bus.sent(topics.SERVO_TARGET)[-1].weight)
    # Riding: the servo gets no weight on any point (and the stage machine sees none of them
    # visible, so it looks for them and fails the stage if they do not turn up).
    assert not weights.any() if riding else weights.all()
