import asyncio
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from robotap import messages as m
from robotap import topics
from robotap.bus import BusConfig, ZenohBus
from robotap.bus.config import BusAccess, BusTls
from robotap.bus.zenoh_bus import zenoh_config


def frame(seq: int, rng: np.random.Generator) -> tuple[np.ndarray, m.CameraFrame]:
    img = rng.integers(0, 256, (600, 600, 3), dtype=np.uint8)  # 1.08 MB
    return img, m.CameraFrame.from_image(img, frame_seq=seq, capture_ns=seq,
                                         stamp_ns=time.monotonic_ns())


async def wait_for_peer(bus: ZenohBus, timeout_s: float = 5.0) -> None:
    t0 = time.monotonic()
    while not bus.peers():
        if time.monotonic() - t0 > timeout_s:
            raise TimeoutError("zenoh peers did not connect on loopback")
        await asyncio.sleep(0.05)
    await asyncio.sleep(0.2)  # subscriber declarations propagate after the link is up


async def test_two_sessions_one_process_carry_1mb_frames_intact(loopback_endpoint):
    rng = np.random.default_rng(0)
    a = await ZenohBus.open(BusConfig(listen=[loopback_endpoint]))
    b = await ZenohBus.open(BusConfig(connect=[loopback_endpoint]))
    try:
        sub = b.subscribe(topics.GRIPPER_COMMAND)  # queued, so every sample counts
        frames = b.subscribe(topics.CAMERA_FRAME)
        await wait_for_peer(a)
        img, msg = frame(1, rng)
        a.publish(topics.CAMERA_FRAME, msg)
        got = await asyncio.wait_for(frames.recv(), 5)
        assert got.frame_seq == 1 and np.array_equal(got.image(), img)
        for i in range(10):
            a.publish(topics.GRIPPER_COMMAND, m.GripperCommand(stamp_ns=i, action="close"))
        seen = [(await asyncio.wait_for(sub.recv(), 5)).stamp_ns for _ in range(10)]
        assert seen == list(range(10))
    finally:
        await a.close()
        await b.close()


async def test_wrong_payload_is_counted_and_subscriber_keeps_working(loopback_endpoint):
    a = await ZenohBus.open(BusConfig(listen=[loopback_endpoint]))
    b = await ZenohBus.open(BusConfig(connect=[loopback_endpoint]))
    try:
        sub = b.subscribe(topics.WRENCH)
        await wait_for_peer(a)
        key = a.full_key(topics.WRENCH.key)
        a._session.put(key, b"garbage")                                      # not msgpack
        a._session.put(key, a.encode(m.GripperCommand(stamp_ns=0, action="open")))  # wrong type
        a.publish(topics.WRENCH, m.Wrench(stamp_ns=5, force=[1, 2, 3], torque=[0, 0, 0]))
        got = await asyncio.wait_for(sub.recv(), 5)
        assert got.force == [1, 2, 3]
        assert b.stats()["ft/wrench"].decode_errors == 2
    finally:
        await a.close()
        await b.close()


async def test_namespaces_isolate_robots(loopback_endpoint):
    a = await ZenohBus.open(BusConfig(listen=[loopback_endpoint], namespace="left"))
    b = await ZenohBus.open(BusConfig(connect=[loopback_endpoint], namespace="right"))
    try:
        sub = b.subscribe(topics.WRENCH)
        await wait_for_peer(a)
        a.publish(topics.WRENCH, m.Wrench(stamp_ns=5, force=[1, 2, 3], torque=[0, 0, 0]))
        await asyncio.sleep(0.3)
        assert sub.poll() is None
    finally:
        await a.close()
        await b.close()


async def test_query_reply_across_sessions(loopback_endpoint):
    a = await ZenohBus.open(BusConfig(listen=[loopback_endpoint]))
    b = await ZenohBus.open(BusConfig(connect=[loopback_endpoint]))
    try:
        a.serve("status", lambda req: m.RunEvent(stamp_ns=1, kind="status", detail=f"got {req!r}"))
        await wait_for_peer(b)
        [reply] = await b.query("status", m.RunEvent, payload=b"ping", timeout_s=3.0)
        assert reply.detail == "got b'ping'"
    finally:
        await a.close()
        await b.close()


async def test_two_processes_exchange_1mb_frames(loopback_endpoint):
    rng = np.random.default_rng(1)
    peer = Path(__file__).with_name("echo_peer.py")
    bus = await ZenohBus.open(BusConfig(listen=[loopback_endpoint], namespace="echo"))
    proc = subprocess.Popen([sys.executable, str(peer), loopback_endpoint, "3"],
                            stdout=subprocess.PIPE, text=True)
    try:
        echoes = bus.subscribe(topics.TRACKS)
        line = await asyncio.wait_for(asyncio.to_thread(proc.stdout.readline), 30)
        assert line.strip() == "ready"
        await wait_for_peer(bus, 10)
        for seq in range(3):
            img, msg = frame(seq, rng)
            bus.publish(topics.CAMERA_FRAME, msg)
            echo = await asyncio.wait_for(echoes.recv(), 10)
            pts, _, _ = echo.arrays()
            assert echo.frame_seq == seq
            assert pts[0, 1] == img.size
            assert pts[0, 0] == pytest.approx(float(img.astype(np.uint64).sum()), rel=1e-6)
        assert await asyncio.to_thread(proc.wait, 20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        await bus.close()


def test_config_is_never_zenoh_default():
    zc = zenoh_config(BusConfig())
    text = str(zc)
    assert '"multicast"' in text or "multicast" in text
    assert zc.get_json("scouting/multicast/enabled") == "false"
    assert zc.get_json("listen/endpoints") == "[]"
    assert zc.get_json("mode") == '"peer"'


@pytest.mark.parametrize("ep,ok", [
    ("tcp/127.0.0.1:7447", True), ("tcp/localhost:7447", True), ("tcp/[::1]:7447", True),
    ("tcp/0.0.0.0:7447", False), ("tcp/192.168.1.5:7447", False), ("127.0.0.1:7447", False),
])
def test_listen_endpoints_are_loopback_unless_allowed(ep, ok):
    if ok:
        BusConfig(listen=[ep])
    else:
        with pytest.raises(ValueError):
            BusConfig(listen=[ep])
    # On the network: only as TLS with mutual authentication and access control.
    with pytest.raises(ValueError, match="needs \\[bus.tls\\]"):
        BusConfig(listen=["tcp/0.0.0.0:7447"], allow_remote=True)
    BusConfig(listen=["tls/0.0.0.0:7447"], allow_remote=True,
              tls=BusTls("ca.pem", "robot.pem", "robot.key"), access=BusAccess(["robot"]))


async def test_local_subscribers_get_the_object_once_and_peers_get_a_copy_once(loopback_endpoint):
    a = await ZenohBus.open(BusConfig(listen=[loopback_endpoint]))
    b = await ZenohBus.open(BusConfig(connect=[loopback_endpoint]))
    try:
        local = a.subscribe(topics.GRIPPER_COMMAND)
        remote = b.subscribe(topics.GRIPPER_COMMAND)
        await wait_for_peer(a)
        msg = m.GripperCommand(stamp_ns=42, action="close")
        a.publish(topics.GRIPPER_COMMAND, msg)
        assert local.poll() is msg                      # same object, delivered at publish
        got = await asyncio.wait_for(remote.recv(), 5)
        assert got == msg and got is not msg
        await asyncio.sleep(0.3)
        assert local.poll() is None and remote.poll() is None  # no echo, no duplicate
    finally:
        await a.close()
        await b.close()
