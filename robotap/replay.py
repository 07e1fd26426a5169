"""Re-run some actors of a recorded run against what they received, and say where their
outputs differ from the recorded ones (`robotap-replay RUN --only tracker,sequencer,servo`).

The run's `bus.log` (`robotap/runlog.py`) holds every message with its time on the run's
clock. The chosen actors are built from the run's effective config (`config.json`) and plan,
on an in-memory bus and a fake clock that jumps from one recorded time to the next; every
recorded message on a topic they consume and do not themselves produce is published again at
its time, and what they publish is compared, message by message and byte for byte, with
what they published in the run. Nothing changed -> identical; a changed tracker, selection
or gain -> the first message that differs, per topic.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from pathlib import Path

import msgspec

from robotap import topics
from robotap.clock import FakeClock
from robotap.runlog import LogRecord

# Timing-only traffic: a replay on a fake clock does not reproduce the wall-clock cadence of
# heartbeats, and events carry the run's own notes.
NOT_COMPARED = {topics.HEARTBEAT.key, topics.EVENTS.key}
_BY_KEY = {t.key: t for t in topics.ALL}
# Measurements of this machine's wall clock, carried for latency figures: never the same twice.
WALL_FIELDS = ("wall_ns", "compute_ns")


def comparable(bus, key: str, payload: bytes) -> bytes:
    """`payload` with its wall-clock measurements zeroed, re-encoded."""
    topic = _BY_KEY[key]
    msg = bus.decode(topic, payload)
    wall = {f: 0 for f in WALL_FIELDS if f in topic.type.__struct_fields__}
    return bus.encode(msgspec.structs.replace(msg, **wall) if wall else msg)


@dataclass
class TopicDiff:
    """One compared topic: how many messages each side has, how many agree from the start,
    and the time (run clock, ns) of the first that differs (None: none)."""

    key: str
    recorded: int
    replayed: int
    agreeing_prefix: int
    first_difference_ns: int | None = None

    @property
    def identical(self) -> bool:
        return self.recorded == self.replayed == self.agreeing_prefix


@dataclass
class ReplayReport:
    actors: list[str]
    fed: dict[str, int] = field(default_factory=dict)  # topic -> messages published again
    topics: list[TopicDiff] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        return all(t.identical for t in self.topics)

    def table(self) -> str:
        rows = [f"replayed {', '.join(self.actors)}; fed " +
                ", ".join(f"{k} {n}" for k, n in sorted(self.fed.items())),
                f"{'topic':<24} {'recorded':>9} {'replayed':>9} {'agree':>7}  first difference"]
        for t in self.topics:
            first = "-" if t.identical else (
                f"at {t.first_difference_ns / 1e9:.3f} s" if t.first_difference_ns is not None
                else "count")
            rows.append(f"{t.key:<24} {t.recorded:>9} {t.replayed:>9} {t.agreeing_prefix:>7}  {first}")
        rows.append("identical" if self.identical else "DIFFERENT")
        return "\n".join(rows)


def feed_and_compare_keys(actor_classes: list[type]) -> tuple[set[str], set[str]]:
    """(topics to publish again, topics to compare) for actors of these classes."""
    inputs = {t.key for cls in actor_classes for t in getattr(cls, "inputs", ())}
    outputs = {t.key for cls in actor_classes for t in getattr(cls, "outputs", ())}
    return inputs - outputs - NOT_COMPARED, outputs - NOT_COMPARED


class ReplayClock(FakeClock):
    """The fake clock, plus the order a simulated run had at one instant: the devices'
    messages of time t (a frame, a gripper state) are published before the actors' own
    deadlines at t wake (they were registered earlier, SimClock wakes in deadline then
    registration order), so `jump_to(t)` moves time without waking anyone, and
    `advance(0)` then wakes the sleepers due at t."""

    def jump_to(self, t_ns: int) -> None:
        self._now = max(self._now, t_ns)


async def replay(records: list[LogRecord], actors: list, bus, clock: ReplayClock,
                 settle_passes: int = 20) -> ReplayReport:
    """Run `actors` (built on `bus` and `clock`, a FakeBus and a ReplayClock at the first
    record's time) against `records`; compare what they publish with the records."""
    feed, compare = feed_and_compare_keys([type(a) for a in actors])
    report = ReplayReport(actors=[a.name for a in actors])
    replayed: dict[str, list[tuple[int, bytes]]] = {k: [] for k in compare}

    def tap(topic, msg) -> None:
        if topic.key in compare:
            replayed[topic.key].append((clock.now_ns(),
                                        comparable(bus, topic.key, bus.encode(msg))))

    bus.add_tap(tap)
    tasks = [asyncio.create_task(a.run(), name=a.name) for a in actors]

    async def settle() -> None:
        for _ in range(settle_passes):
            await asyncio.sleep(0)

    try:
        await settle()
        woken_at = None  # the time whose deadlines were last woken
        for rec in records:
            if rec.key not in feed and rec.key not in compare:
                continue
            if rec.t_ns > clock.now_ns():
                # Everything due before t; t itself with nobody woken yet.
                await clock.advance(rec.t_ns - 1 - clock.now_ns())
                clock.jump_to(rec.t_ns)
            if rec.key in feed:
                topic = _BY_KEY[rec.key]
                bus.publish(topic, bus.decode(topic, rec.payload))
                report.fed[rec.key] = report.fed.get(rec.key, 0) + 1
                await settle()
            elif woken_at != rec.t_ns:
                # The run produced an output at t before the inputs that follow it in the
                # log: the actors' deadlines at t came first. Wake them now.
                woken_at = rec.t_ns
                await clock.advance(0)
                await settle()
        # The run ended at its last record: what was in flight then (a track held for the
        # perception latency) was never published, so time stops here too.
        last = records[-1].t_ns
        if last > clock.now_ns():
            await clock.advance(last - clock.now_ns())
            await settle()
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    recorded: dict[str, list[tuple[int, bytes]]] = {k: [] for k in compare}
    for rec in records:
        if rec.key in compare:
            recorded[rec.key].append((rec.t_ns, comparable(bus, rec.key, rec.payload)))
    for key in sorted(compare):
        a, b = recorded[key], replayed[key]
        if not a and not b:
            continue
        same = 0
        while same < min(len(a), len(b)) and a[same] == b[same]:
            same += 1
        first = None
        if same < min(len(a), len(b)):
            first = a[same][0]
        report.topics.append(TopicDiff(key, len(a), len(b), same, first))
    return report


def run_folder_files(run: Path) -> tuple[Path, Path]:
    """(bus.log, config.json) of a run folder; an episode's config is its batch's, one up."""
    log = run / "bus.log"
    if not log.exists():
        raise FileNotFoundError(f"{log}: no bus log (run with runtime.bus_log = true)")
    for folder in (run, run.parent):
        if (folder / "config.json").exists():
            return log, folder / "config.json"
    raise FileNotFoundError(f"no config.json in {run} or {run.parent}")
