import asyncio

import numpy as np

from robotap import messages as m
from robotap import topics
from robotap.actors.base import ActorContext
from robotap.actors.recorder import RecorderActor, RecorderConfig
from robotap.bus import FakeBus
from robotap.clock import FakeClock
from robotap.demo_format import read_demo
from robotap.drivers.protocols import ArmState

from .helpers import MS, start


class PoseArm:
    dof = 4

    def __init__(self, clock):
        self.clock = clock

    async def read(self):
        t = self.clock.now_ns()
        return ArmState(np.array([0.1 * t / 1e9, 0, 0.3]), np.array([1.0, 0, 0, 0]),
                        np.array([0.1, 0, 0, 0, 0, 0]), t)


async def queued_keys(keys: asyncio.Queue):
    """The keys put on `keys`, until a None."""
    while (k := await keys.get()) is not None:
        yield k


async def test_keys_record_a_demo_in_the_demo_format_and_toggle_the_gripper(tmp_path):
    bus, clock = FakeBus(), FakeClock()
    keys: asyncio.Queue = asyncio.Queue()
    cfg = RecorderConfig(out_dir=str(tmp_path), task="teach")
    actor = RecorderActor("recorder", ActorContext(bus, clock), PoseArm(clock), cfg, queued_keys(keys))
    task = await start(actor)
    await keys.put("r")
    await clock.advance(0)
    for seq in range(5):
        if seq == 2:
            await keys.put("g")
            await clock.advance(0)
        t = clock.now_ns()
        bus.publish(topics.GRIPPER_STATE, m.GripperState(stamp_ns=t, width_m=0.08, opening=0.94))
        bus.publish(topics.WRENCH, m.Wrench(stamp_ns=t, force=[0, 0, -0.8], torque=[0, 0, 0]))
        img = np.full((24, 32, 3), seq, np.uint8)
        bus.publish(topics.CAMERA_FRAME, m.CameraFrame.from_image(img, frame_seq=seq, capture_ns=t, stamp_ns=t))
        await clock.advance(100 * MS)
    await keys.put("r")
    await keys.put("q")
    await asyncio.wait_for(task, 2)
    [path] = actor.written
    demo = read_demo(path)
    assert demo.frames.shape == (5, 24, 32, 3) and demo.frames[3, 0, 0, 0] == 3
    assert demo.metadata.source == "robot" and abs(demo.metadata.control_hz - 10.0) < 1e-6
    np.testing.assert_allclose(demo.array("ee_pose")[:, 0], [0.0, 0.01, 0.02, 0.03, 0.04], atol=1e-9)
    np.testing.assert_allclose(demo.array("wrench")[:, 2], -0.8)
    [grip] = bus.sent(topics.GRIPPER_COMMAND)
    assert grip.width_m == 0.0  # first toggle closes


class TeachArm(PoseArm):
    """An arm with a teaching mode that records when it is switched."""

    def __init__(self, clock):
        super().__init__(clock)
        self.modes = []

    async def set_teaching(self, enabled):
        self.modes.append(enabled)


async def test_the_arm_is_taught_only_while_a_recording_runs_and_the_state_is_shown(tmp_path):
    bus, clock = FakeBus(), FakeClock()
    keys: asyncio.Queue = asyncio.Queue()
    lines = []
    arm = TeachArm(clock)
    actor = RecorderActor("recorder", ActorContext(bus, clock), arm,
                          RecorderConfig(out_dir=str(tmp_path), task="teach"), queued_keys(keys),
                          display=lines.append)
    task = await start(actor)

    async def frames(n):
        for seq in range(n):
            t = clock.now_ns()
            img = np.full((8, 8, 3), seq, np.uint8)
            bus.publish(topics.CAMERA_FRAME, m.CameraFrame.from_image(
                img, frame_seq=seq, capture_ns=t, stamp_ns=t))
            await clock.advance(100 * MS)

    async def key(k):
        await keys.put(k)
        for _ in range(20):  # the key reaches the actor, a written demo reaches the disk
            await clock.advance(0)
            await asyncio.sleep(0.01)

    await key("r")
    assert arm.modes == [True] and actor.teaching
    await frames(12)
    await key("x")  # discarded: teaching off, nothing written
    assert arm.modes == [True, False] and not actor.written
    await key("r")
    await frames(3)
    await key("r")  # saved: teaching off, one demo
    assert arm.modes == [True, False, True, False]
    assert [p.name for p in actor.written] == ["teach_0000.npz"]
    assert read_demo(actor.written[0]).frames.shape[0] == 3
    await key("r")  # a recording still running when the recorder quits: saved, arm released
    await frames(2)
    await keys.put("q")
    await asyncio.wait_for(task, 2)
    assert arm.modes[-1] is False and len(actor.written) == 2
    # About a line a second while recording (every 10th frame at 10 Hz), each line once.
    assert any(line.startswith("REC teach demo 0: 9 frames, 0.8 s") for line in lines), lines
    assert all(a != b for a, b in zip(lines, lines[1:], strict=False)), lines
    assert lines[-1] == "recorder done: 2 demos written"
    assert any(line.startswith("writing ") for line in lines)


async def test_a_failing_key_reader_saves_the_demo_under_way_and_ends_the_recorder(tmp_path):
    # The terminal's reader raising (or the keys ending) must not leave the recorder waiting
    # for keys forever with the arm limp: it ends as on q, saving what it recorded.
    bus, clock = FakeBus(), FakeClock()
    arm = TeachArm(clock)

    async def broken_keys():
        yield "r"
        await asyncio.sleep(0.05)
        raise OSError("terminal gone")

    actor = RecorderActor("recorder", ActorContext(bus, clock), arm,
                          RecorderConfig(out_dir=str(tmp_path), task="teach"), broken_keys())
    task = await start(actor)
    await clock.advance(0)
    t = clock.now_ns()
    bus.publish(topics.CAMERA_FRAME, m.CameraFrame.from_image(
        np.zeros((24, 32, 3), np.uint8), frame_seq=0, capture_ns=t, stamp_ns=t))
    await clock.advance(100 * MS)
    await asyncio.wait_for(task, 2)
    [path] = actor.written
    assert read_demo(path).frames.shape == (1, 24, 32, 3)
    assert arm.modes == [True, False]
