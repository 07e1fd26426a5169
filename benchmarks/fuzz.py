"""The bus fuzz campaign at scale (robotap/actors/fuzz_campaign.py): hostile payloads for every
topic through the real decode path into the consuming actors (tracker, servo, sequencer,
force, gripper, F/T, arm), on an in-memory bus with a fake clock.

    robotap-bench fuzz [--per-topic 50000] [--seed 0]

Prints per topic: tried, refused at decode (counted), accepted (valid messages), then the
actors that crashed and the unsafe arm commands (non-finite or over the limits), and one JSON
line `{"bench": "fuzz", "payloads": N, "crashes": 0, "unsafe_commands": 0, ...}`.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import time

from robotap.actors.fuzz_campaign import run_campaign


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="robotap-bench fuzz")
    ap.add_argument("--per-topic", type=int, default=50_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.per_topic < 1:
        ap.error("--per-topic must be >= 1")
    logging.disable(logging.WARNING)  # the refusals are counted; their warnings are noise here
    t0 = time.perf_counter()
    result = asyncio.run(run_campaign(args.per_topic, args.seed))
    wall = time.perf_counter() - t0
    print(f"{'topic':<24} {'tried':>8} {'refused':>8} {'accepted':>8}")
    for key, r in result.topics.items():
        print(f"{key:<24} {r.tried:>8} {r.refused:>8} {r.accepted:>8}")
    print(f"crashed actors: {result.crashed or 'none'}; unsafe arm commands: "
          f"{len(result.unsafe_commands)} of {result.arm_commands}; {wall:.1f} s")
    print(json.dumps({
        "bench": "fuzz", "payloads": result.payloads, "crashes": len(result.crashed),
        "unsafe_commands": len(result.unsafe_commands), "arm_commands": result.arm_commands,
        "refused": sum(r.refused for r in result.topics.values()),
        "accepted": sum(r.accepted for r in result.topics.values()),
        "per_topic": args.per_topic, "seed": args.seed, "wall_s": round(wall, 1)}))
    return 0 if not result.crashed and not result.unsafe_commands else 1


if __name__ == "__main__":
    raise SystemExit(main())
