"""Hostile payloads for every topic: what a fuzzer or an attacker on the bus would send.

`hostile_payloads(topic, n, rng)` yields `n` msgpack payloads made from a valid message of
the topic (`sample_message`) by seeded random mutations: fields replaced by values of the
wrong type, out of range, non-finite, huge or deeply nested; arrays with wrong dtypes, ranks,
shapes and byte counts; fields dropped or added; payloads truncated, bit-flipped or random.
Used by the fuzz tests (tests/actors/test_fuzz.py) and `robotap-bench fuzz`; nothing here is
used by the runtime.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import msgspec
import numpy as np

from robotap import messages as m
from robotap import topics
from robotap.topics import Topic

_DTYPES = ["float32", "float64", "int32", "int64", "uint8", "bool", "float16", "object", "M8",
           "O8", "<f4", "", "x" * 300]


def sample_message(topic: Topic[Any], n_points: int = 16) -> msgspec.Struct:
    """A valid message of `topic` (16 points, a 120x160 frame)."""
    pts = np.tile(np.array([[80.0, 60.0]], np.float32), (n_points, 1))
    ones = np.ones(n_points, np.float32)
    ids = np.arange(100, 100 + n_points, dtype=np.int32)
    t = 1_000_000_000
    by_type: dict[type, msgspec.Struct] = {
        m.CameraFrame: m.CameraFrame.from_image(np.zeros((120, 160, 3), np.uint8), frame_seq=1,
                                                capture_ns=t, stamp_ns=t),
        m.PointTracks: m.PointTracks.build(pts, ones, ids, stamp_ns=t, frame_seq=1,
                                           capture_ns=t, stage=0),
        m.ServoTarget: m.ServoTarget(stamp_ns=t, stage=0, phase="follow", goal=m.pack(pts),
                                     weight=m.pack(ones), point_ids=m.pack(ids)),
        m.QuerySelection: m.QuerySelection(stamp_ns=t, stage=0),
        m.StageStatus: m.StageStatus(stamp_ns=t, stage=0, name="reach", kind="servo"),
        m.VelocityCommand: m.VelocityCommand(stamp_ns=t, twist=[0.01, 0.0, 0.0, 0.0],
                                             capture_ns=t),
        m.ForcePhase: m.ForcePhase(stamp_ns=t, active=True, target_n=1.5, stage=0),
        m.ForceCommand: m.ForceCommand(stamp_ns=t, active=True, vz=0.001, target_n=1.5),
        m.GripperCommand: m.GripperCommand(stamp_ns=t, action="close"),
        m.GripperState: m.GripperState(stamp_ns=t, width_m=0.05, opening=0.6),
        m.Wrench: m.Wrench(stamp_ns=t, force=[0.0, 0.0, 1.0], torque=[0.0, 0.0, 0.0]),
        m.TareRequest: m.TareRequest(stamp_ns=t, stage=2),
        m.Heartbeat: m.Heartbeat(stamp_ns=t, actor="servo", seq=1),
        m.ProtectiveStop: m.ProtectiveStop(stamp_ns=t, reason="fuzz"),
        m.RunEvent: m.RunEvent(stamp_ns=t, kind="restart"),
    }
    return by_type[topic.type]


def _deep(depth: int) -> Any:
    out: Any = 0
    for _ in range(depth):
        out = [out]
    return out


def _random_array(rng: np.random.Generator) -> list:
    dtype = _DTYPES[rng.integers(len(_DTYPES))]
    rank = int(rng.integers(0, 5))
    shape = [int(x) for x in rng.choice([-1, 0, 1, 2, 3, 16, 1 << 20, 1 << 40], size=rank)]
    nbytes = int(rng.choice([0, 1, 4, 8, 12, 64, 128, 256]))
    return [dtype, shape, rng.bytes(nbytes)]


def _random_value(rng: np.random.Generator) -> Any:
    pool = [None, True, -1, 0, 1, 99, -(2**63), 2**63 - 1, 2**64 - 1, 1e308, -1e308,
            float("nan"), float("inf"), float("-inf"), "", "x" * 5000, "servo", [], {},
            {"a": 1}, b"\x00" * 7]
    k = int(rng.integers(len(pool) + 4))
    if k < len(pool):
        return pool[k]
    if k == len(pool):
        return _random_array(rng)
    if k == len(pool) + 1:
        return [float(x) for x in rng.normal(0, 1e3, size=int(rng.integers(0, 9)))]
    if k == len(pool) + 2:
        return _deep(int(rng.integers(50, 400)))
    return rng.bytes(int(rng.integers(0, 64)))


def _mutate_array(value: list, rng: np.random.Generator) -> list:
    dtype, shape, data = value
    what = int(rng.integers(5))
    if what == 0:
        return [_DTYPES[rng.integers(len(_DTYPES))], shape, data]
    if what == 1:
        return [dtype, [], data]                          # 0-d
    if what == 2:
        return [dtype, [*shape, 2], data]                  # wrong rank
    if what == 3:
        return [dtype, shape, data[: max(0, len(data) - int(rng.integers(1, 9)))]]
    if dtype == "float32" and len(data) % 4 == 0 and data:
        a = np.frombuffer(data, np.float32).copy()
        a[int(rng.integers(a.size))] = rng.choice([np.nan, np.inf, -1e30, 7.0])
        return [dtype, shape, a.tobytes()]
    return [dtype, shape, data]


def _mutate(raw: dict, rng: np.random.Generator) -> dict:
    out = dict(raw)
    for _ in range(int(rng.integers(1, 4))):
        key = list(out)[int(rng.integers(len(out)))] if out else None
        what = int(rng.integers(6))
        if key is None or what == 0:
            out[f"unknown_{int(rng.integers(100))}"] = _random_value(rng)
        elif what == 1:
            out.pop(key)
        elif what == 2 and isinstance(out[key], list) and len(out[key]) == 3 and isinstance(
                out[key][0], str):
            out[key] = _mutate_array(out[key], rng)
        else:
            out[key] = _random_value(rng)
    return out


def hostile_payloads(topic: Topic[Any], n: int, rng: np.random.Generator) -> Iterator[bytes]:
    """`n` payloads for `topic`, seeded by `rng`: 80 % field mutations of a valid message,
    the rest truncations, bit flips, random bytes and deeply nested msgpack."""
    good = msgspec.msgpack.encode(sample_message(topic))
    raw = msgspec.msgpack.decode(good)
    enc = msgspec.msgpack.Encoder()
    for _ in range(n):
        r = rng.random()
        if r < 0.8:
            try:
                yield enc.encode(_mutate(raw, rng))
            except (OverflowError, ValueError, TypeError):
                yield good[: len(good) // 2]
        elif r < 0.86:
            yield good[: int(rng.integers(len(good)))]
        elif r < 0.92:
            b = bytearray(good)
            for _ in range(int(rng.integers(1, 4))):
                b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
            yield bytes(b)
        elif r < 0.96:
            yield rng.bytes(int(rng.integers(0, 256)))
        else:  # nested arrays 10k deep: a decoder that recursed would blow the stack
            yield b"\x91" * int(rng.integers(1000, 20000)) + b"\xc0"


FUZZED_TOPICS: tuple[Topic[Any], ...] = topics.ALL
