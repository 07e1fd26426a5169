"""Bus latency and throughput: ZenohBus vs raw zenoh-python, in-process and cross-process.

Latency is publish -> the moment the subscriber's code holds the decoded message: for raw
zenoh that is inside zenoh's callback thread (payload copied out with `to_bytes`); for
ZenohBus it is inside an asyncio coroutine after `await sub.recv()` (decode + one hop into
the loop). CLOCK_MONOTONIC is system-wide, so one-way latency across processes is read
from the timestamp the sender put in the message.

    robotap-bench bus [--count 400] [--frames 100]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np

from robotap import messages as m
from robotap import topics
from robotap.bus import BusConfig, ZenohBus
from robotap.bus.zenoh_bus import zenoh_config

SMALL = 64
FRAME_SHAPE = (480, 640, 3)  # 921,600 bytes
RAW_KEY = "bench/raw"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def small_command(now: int) -> m.VelocityCommand:
    return m.VelocityCommand(stamp_ns=now, twist=[0.01, -0.02, 0.0, 0.001])


def frame_message(img: np.ndarray, seq: int) -> m.CameraFrame:
    return m.CameraFrame.from_image(img, frame_seq=seq, capture_ns=time.monotonic_ns(),
                                    stamp_ns=time.monotonic_ns())


def stats_us(lat_ns: list[int]) -> dict[str, float]:
    a = np.asarray(lat_ns, np.float64) / 1e3
    if a.size == 0:
        return {"n": 0, "p50": float("nan"), "p99": float("nan")}
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}


# ---------------------------------------------------------------- our layer
async def ours_subscriber(bus: ZenohBus, kind: str, count: int, done: asyncio.Event,
                          out: list[int]) -> None:
    topic = topics.ARM_COMMAND if kind == "small" else topics.CAMERA_FRAME
    sub = bus.subscribe(topic)
    done.set()
    # One timeout around the whole run: a per-message wait_for would add a task per sample.
    try:
        async with asyncio.timeout(count * 0.05 + 10):
            while len(out) < count:
                msg = await sub.recv()
                if kind == "frame":
                    msg.image()  # the consumer holds the pixels: a zero-copy view
                out.append(time.monotonic_ns() - msg.stamp_ns)
    except TimeoutError:
        pass  # samples lost under congestion show as n < count


async def ours_publish(bus: ZenohBus, kind: str, count: int, period_s: float) -> None:
    img = np.random.default_rng(0).integers(0, 256, FRAME_SHAPE, dtype=np.uint8)
    for i in range(count):
        if kind == "small":
            bus.publish(topics.ARM_COMMAND, small_command(time.monotonic_ns()))
        else:
            bus.publish(topics.CAMERA_FRAME, frame_message(img, i))
        await asyncio.sleep(period_s)


async def wait_peers(bus: ZenohBus) -> None:
    t0 = time.monotonic()
    while not bus.peers() and time.monotonic() - t0 < 10:
        await asyncio.sleep(0.05)
    await asyncio.sleep(0.3)


async def ours_in_process(kind: str, count: int, period_s: float) -> dict[str, float]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = await ZenohBus.open(BusConfig(listen=[ep], namespace="bench"))
    b = await ZenohBus.open(BusConfig(connect=[ep], namespace="bench"))
    try:
        lat: list[int] = []
        ready = asyncio.Event()
        task = asyncio.create_task(ours_subscriber(b, kind, count, ready, lat))
        await ready.wait()
        await wait_peers(a)
        await ours_publish(a, kind, count, period_s)
        await task
        return stats_us(lat)
    finally:
        await a.close()
        await b.close()


async def ours_throughput(kind: str, seconds: float) -> float:
    """Messages per second delivered into the loop while the sender floods."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = await ZenohBus.open(BusConfig(listen=[ep], namespace="bench"))
    b = await ZenohBus.open(BusConfig(connect=[ep], namespace="bench"))
    topic = topics.GRIPPER_COMMAND if kind == "small" else topics.CAMERA_FRAME
    try:
        sub = b.subscribe(topic)
        await wait_peers(a)
        img = np.random.default_rng(0).integers(0, 256, FRAME_SHAPE, dtype=np.uint8)
        got = 0
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            for _ in range(50 if kind == "small" else 2):
                if kind == "small":
                    a.publish(topic, m.GripperCommand(stamp_ns=0, action="open"))
                else:
                    a.publish(topic, frame_message(img, 0))
            await asyncio.sleep(0)
            while sub.poll() is not None:
                got += 1
        await asyncio.sleep(0.2)
        while sub.poll() is not None:
            got += 1
        return got / seconds
    finally:
        await a.close()
        await b.close()


# ---------------------------------------------------------------- raw zenoh
def raw_session(listen: list[str] | None = None, connect: list[str] | None = None):
    import zenoh

    return zenoh.open(zenoh_config(BusConfig(listen=listen or [], connect=connect or [])))


def raw_subscribe(session, count: int, out: list[int], done: threading.Event):
    def cb(sample) -> None:
        data = sample.payload.to_bytes()
        (stamp,) = struct.unpack_from("<q", data)
        out.append(time.monotonic_ns() - stamp)
        if len(out) >= count:
            done.set()

    return session.declare_subscriber(RAW_KEY, cb)


def raw_publish(session, size: int, count: int, period_s: float) -> None:
    pub = session.declare_publisher(RAW_KEY, express=True)
    body = bytearray(np.random.default_rng(0).integers(0, 256, size, dtype=np.uint8).tobytes())
    for _ in range(count):
        struct.pack_into("<q", body, 0, time.monotonic_ns())
        pub.put(bytes(body))
        time.sleep(period_s)
    pub.undeclare()


def raw_in_process(size: int, count: int, period_s: float) -> dict[str, float]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    a, b = raw_session(listen=[ep]), raw_session(connect=[ep])
    try:
        lat: list[int] = []
        done = threading.Event()
        sub = raw_subscribe(b, count, lat, done)
        t0 = time.monotonic()
        while not list(a.info.peers_zid()) and time.monotonic() - t0 < 10:
            time.sleep(0.05)
        time.sleep(0.3)
        raw_publish(a, size, count, period_s)
        done.wait(3.0)
        sub.undeclare()
        return stats_us(lat)
    finally:
        a.close()
        b.close()


# ---------------------------------------------------------------- cross-process
def peer_main(args: argparse.Namespace) -> int:
    """Subscriber side in a child process: prints 'ready', then one JSON line of stats."""
    if args.impl == "raw":
        s = raw_session(connect=[args.endpoint])
        lat: list[int] = []
        done = threading.Event()
        sub = raw_subscribe(s, args.count, lat, done)
        print("ready", flush=True)
        done.wait(args.count * args.period + 10)
        sub.undeclare()
        s.close()
    else:
        async def run() -> list[int]:
            bus = await ZenohBus.open(BusConfig(connect=[args.endpoint], namespace="bench"))
            try:
                out: list[int] = []
                ready = asyncio.Event()
                task = asyncio.create_task(ours_subscriber(bus, args.kind, args.count, ready, out))
                await ready.wait()
                print("ready", flush=True)
                await task
                return out
            finally:
                await bus.close()
        lat = asyncio.run(run())
    print(json.dumps(stats_us(lat)), flush=True)
    return 0


def cross_process(impl: str, kind: str, count: int, period_s: float) -> dict[str, float]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc_args = [sys.executable, __file__, "--peer", "--impl", impl, "--kind", kind,
                 "--endpoint", ep, "--count", str(count), "--period", str(period_s)]
    if impl == "raw":
        s = raw_session(listen=[ep])
        child = subprocess.Popen(proc_args, stdout=subprocess.PIPE, text=True)
        try:
            assert child.stdout.readline().strip() == "ready"
            t0 = time.monotonic()
            while not list(s.info.peers_zid()) and time.monotonic() - t0 < 10:
                time.sleep(0.05)
            time.sleep(0.3)
            raw_publish(s, SMALL if kind == "small" else int(np.prod(FRAME_SHAPE)), count, period_s)
            out = child.stdout.readline()
            child.wait(20)
        finally:
            s.close()
        return json.loads(out)

    async def run() -> dict[str, float]:
        bus = await ZenohBus.open(BusConfig(listen=[ep], namespace="bench"))
        child = subprocess.Popen(proc_args, stdout=subprocess.PIPE, text=True)
        try:
            line = await asyncio.to_thread(child.stdout.readline)
            assert line.strip() == "ready", line
            await wait_peers(bus)
            await ours_publish(bus, kind, count, period_s)
            out = await asyncio.to_thread(child.stdout.readline)
            await asyncio.to_thread(child.wait, 20)
            return json.loads(out)
        finally:
            await bus.close()

    return asyncio.run(run())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="robotap-bench bus", description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=400, help="64 B messages per latency run")
    ap.add_argument("--frames", type=int, default=100, help="640x480x3 frames per latency run")
    ap.add_argument("--peer", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--impl", default="ours", help=argparse.SUPPRESS)
    ap.add_argument("--kind", default="small", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", default="", help=argparse.SUPPRESS)
    ap.add_argument("--period", type=float, default=0.002, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.peer:
        return peer_main(args)

    small_period, frame_period = 0.002, 0.02
    frame_bytes = int(np.prod(FRAME_SHAPE))
    rows = []
    for where in ("in-process", "cross-process"):
        for kind, n, period, size in (("small", args.count, small_period, SMALL),
                                      ("frame", args.frames, frame_period, frame_bytes)):
            if where == "in-process":
                raw = raw_in_process(size, n, period)
                ours = asyncio.run(ours_in_process(kind, n, period))
            else:
                raw = cross_process("raw", kind, n, period)
                ours = cross_process("ours", kind, n, period)
            rows.append((where, kind, raw, ours))
    thr_small = asyncio.run(ours_throughput("small", 1.0))
    thr_frame = asyncio.run(ours_throughput("frame", 1.0))

    print(f"{'path':<14} {'payload':<12} {'raw p50 us':>11} {'raw p99 us':>11} "
          f"{'ours p50 us':>12} {'ours p99 us':>12} {'p50 ratio':>10} {'n':>5}")
    for where, kind, raw, ours in rows:
        label = "64 B command" if kind == "small" else "640x480x3"
        print(f"{where:<14} {label:<12} {raw['p50']:>11.1f} {raw['p99']:>11.1f} "
              f"{ours['p50']:>12.1f} {ours['p99']:>12.1f} {ours['p50'] / raw['p50']:>10.2f} "
              f"{ours['n']:>5}")
    print(f"throughput (ours, in-process): {thr_small:,.0f} commands/s, {thr_frame:,.0f} frames/s "
          f"({thr_frame * frame_bytes / 1e6:,.0f} MB/s)")
    ip_small, ip_frame = rows[0], rows[1]
    cp_small, cp_frame = rows[2], rows[3]
    print(json.dumps({
        "bench": "bus",
        "p50_us_64B": round(ip_small[3]["p50"], 1),
        "p50_us_1MB": round(ip_frame[3]["p50"], 1),
        "raw_p50_us_64B": round(ip_small[2]["p50"], 1),
        "raw_p50_us_1MB": round(ip_frame[2]["p50"], 1),
        "p50_ratio_64B": round(ip_small[3]["p50"] / ip_small[2]["p50"], 3),
        "p50_ratio_1MB": round(ip_frame[3]["p50"] / ip_frame[2]["p50"], 3),
        "p99_us_1MB": round(ip_frame[3]["p99"], 1),
        "xproc_p50_us_64B": round(cp_small[3]["p50"], 1),
        "xproc_p50_us_1MB": round(cp_frame[3]["p50"], 1),
        "xproc_raw_p50_us_64B": round(cp_small[2]["p50"], 1),
        "xproc_raw_p50_us_1MB": round(cp_frame[2]["p50"], 1),
        "throughput_msgs_per_s_64B": round(thr_small),
        "throughput_frames_per_s": round(thr_frame, 1),
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
