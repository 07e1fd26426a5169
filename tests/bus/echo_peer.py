"""A second process for the zenoh tests: echoes camera frames back as tracks of their size."""

import asyncio
import sys
import time

import numpy as np

from robotap import messages as m
from robotap import topics
from robotap.bus import BusConfig, ZenohBus


async def main(endpoint: str, count: int) -> None:
    async with await ZenohBus.open(BusConfig(connect=[endpoint], namespace="echo")) as bus:
        sub = bus.subscribe(topics.CAMERA_FRAME)
        print("ready", flush=True)
        for _ in range(count):
            f = await asyncio.wait_for(sub.recv(), 20)
            img = f.image()
            checksum = float(img.astype(np.uint64).sum())
            bus.publish(topics.TRACKS, m.PointTracks.build(
                np.array([[checksum, img.size]], np.float32), np.ones(1), np.zeros(1),
                stamp_ns=time.monotonic_ns(), frame_seq=f.frame_seq, capture_ns=f.capture_ns))
        await asyncio.sleep(0.2)


if __name__ == "__main__":
    asyncio.run(main(sys.argv[1], int(sys.argv[2])))
