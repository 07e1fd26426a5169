import threading

import numpy as np
from rerun.chunk import RrdReader

from robotap import messages as m
from robotap import topics
from robotap.actors.base import ActorContext
from robotap.actors.monitor import MonitorActor
from robotap.arrays import pack
from robotap.bus import FakeBus
from robotap.clock import FakeClock
from robotap.rerun_view import RerunConfig

from .helpers import MS, grid, start, stop


def entities(path):
    out = {}
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        out.setdefault(str(chunk.entity_path), []).append(batch)
    return out


async def test_overlays_reach_the_recording_and_the_file_appears_only_when_finished(tmp_path):
    bus, clock = FakeBus(), FakeClock()
    actor = MonitorActor("monitor", ActorContext(bus, clock), RerunConfig(path="run.rrd"), tmp_path)
    task = await start(actor)
    p = grid()
    goal = p + 4.0
    for seq in range(3):
        t = seq * 100 * MS
        img = np.full((120, 160, 3), 40 * seq, np.uint8)
        bus.publish(topics.CAMERA_FRAME, m.CameraFrame.from_image(img, frame_seq=seq,
                                                                  capture_ns=t, stamp_ns=t))
        bus.publish(topics.SERVO_TARGET, m.ServoTarget(
            stamp_ns=t, stage=0, phase="final", goal=pack(goal), weight=pack(np.ones(len(p), np.float32)),
            point_ids=pack(np.arange(len(p), dtype=np.int32))))
        bus.publish(topics.TRACKS, m.PointTracks.build(p, np.ones(len(p)), np.arange(len(p)),
                                                       stamp_ns=t, frame_seq=seq, capture_ns=t, stage=0))
        bus.publish(topics.STAGE_STATUS, m.StageStatus(stamp_ns=t, stage=0, name="reach",
                                                       kind="servo", phase="final"))
        bus.publish(topics.ARM_COMMAND, m.VelocityCommand(stamp_ns=t, twist=[0.01, 0, 0, 0]))
        await clock.advance(100 * MS)
    assert not (tmp_path / "run.rrd").exists() and (tmp_path / "run.rrd.partial").exists()
    await stop(task)
    await actor.on_stop()
    assert actor.recording_path == tmp_path / "run.rrd"
    assert not (tmp_path / "run.rrd.partial").exists()
    ents = entities(tmp_path / "run.rrd")
    for path in ("/camera/image", "/camera/points", "/camera/goals", "/camera/motion", "/stage",
                 "/plots/error_px/p30", "/plots/velocity/vx"):
        assert path in ents, f"{path} missing from the recording: {sorted(ents)}"
    goals = ents["/camera/goals"][-1].column("Points2D:positions").to_pylist()[-1]
    np.testing.assert_allclose(np.array(goals), goal, atol=1e-4)
    err = ents["/plots/error_px/p30"][-1].column("Scalars:scalars").to_pylist()[-1]
    assert np.isclose(err[0], 4.0 * np.sqrt(2), atol=1e-3)
    text = ents["/stage"][-1].column("TextLog:text").to_pylist()[-1]
    assert "reach" in str(text)


async def test_a_slow_viewer_drops_items_instead_of_blocking(tmp_path):
    bus, clock = FakeBus(), FakeClock()
    actor = MonitorActor("monitor", ActorContext(bus, clock), RerunConfig(sink="none"), tmp_path)
    task = await start(actor)
    actor._queue.maxsize = 1
    gate = threading.Event()
    original = actor._log_item
    actor._log_item = lambda log, item: (gate.wait(5), original(log, item))  # a stuck viewer
    for seq in range(50):
        bus.publish(topics.STAGE_STATUS, m.StageStatus(stamp_ns=seq, stage=0, name="x", kind="servo"))
        await clock.advance(0)
    assert actor.dropped >= 45
    gate.set()
    await stop(task)
    await actor.on_stop()
