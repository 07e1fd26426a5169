import asyncio

import msgspec
import numpy as np
import pytest

from robotap import messages as m
from robotap import topics
from robotap.bus import FakeBus


def tracks(seq: int) -> m.PointTracks:
    return m.PointTracks.build(np.full((3, 2), seq, np.float32), np.ones(3), np.arange(3),
                               stamp_ns=seq, frame_seq=seq, capture_ns=seq)


async def test_latest_subscription_keeps_only_newest_and_counts_drops():
    bus = FakeBus()
    sub = bus.subscribe(topics.TRACKS)
    for seq in range(5):
        bus.publish(topics.TRACKS, tracks(seq))
    got = await sub.recv()
    assert got.frame_seq == 4
    assert sub.poll() is None
    assert bus.stats()["tracker/tracks"].superseded == 4
    assert bus.stats()["tracker/tracks"].dropped == 0  # by design, not a loss
    assert bus.stats()["tracker/tracks"].received == 5


async def test_queue_subscription_keeps_order_and_drops_oldest_beyond_depth():
    bus = FakeBus()
    sub = bus.subscribe(topics.GRIPPER_COMMAND)  # queue, depth 16
    for i in range(20):
        bus.publish(topics.GRIPPER_COMMAND, m.GripperCommand(stamp_ns=i, action="open"))
    got = [sub.poll().stamp_ns for _ in range(16)]
    assert got == list(range(4, 20))
    assert bus.stats()["gripper/command"].dropped == 4


async def test_malformed_and_wrongly_typed_payloads_are_dropped_and_counted():
    bus = FakeBus()
    sub = bus.subscribe(topics.TRACKS)
    bus.inject_raw(topics.TRACKS, b"\xc1not msgpack")
    bus.inject_raw(topics.TRACKS, msgspec.msgpack.encode(m.GripperCommand(stamp_ns=1, action="open")))
    bus.publish(topics.TRACKS, tracks(7))
    assert (await sub.recv()).frame_seq == 7
    assert bus.stats()["tracker/tracks"].decode_errors == 2


async def test_publish_of_wrong_type_is_refused_at_the_sender():
    bus = FakeBus()
    with pytest.raises(TypeError, match="tracker/tracks"):
        bus.publish(topics.TRACKS, m.GripperCommand(stamp_ns=1, action="open"))


async def test_recv_waits_for_a_later_publish():
    bus = FakeBus()
    sub = bus.subscribe(topics.WRENCH)
    waiter = asyncio.create_task(sub.recv())
    await asyncio.sleep(0)
    assert not waiter.done()
    bus.publish(topics.WRENCH, m.Wrench(stamp_ns=3, force=[0, 0, 1.5], torque=[0, 0, 0]))
    assert (await asyncio.wait_for(waiter, 1)).force[2] == 1.5


async def test_query_reaches_the_handler():
    bus = FakeBus()
    bus.serve("status", lambda req: m.RunEvent(stamp_ns=1, kind="status", detail=req.decode()))
    [reply] = await bus.query("status", m.RunEvent, payload=b"hello")
    assert reply.detail == "hello"


async def test_a_closed_subscription_raises_its_own_error_and_ends_iteration():
    from robotap.bus import SubscriptionClosed

    bus = FakeBus()
    sub = bus.subscribe(topics.TRACKS)
    waiting = asyncio.create_task(sub.recv())
    await asyncio.sleep(0)
    bus.unsubscribe(sub)
    with pytest.raises(SubscriptionClosed, match="tracker/tracks"):
        await waiting
    assert not waiting.cancelled()  # an error the supervisor sees, not a silent cancel

    other = bus.subscribe(topics.TRACKS)
    bus.publish(topics.TRACKS, tracks(1))
    bus.unsubscribe(other)
    got = [msg.frame_seq async for msg in other]  # what was delivered, then the end
    assert got == [1]
