"""The fuzz campaign, kept (robotap.actors.fuzz_campaign): 10,000 hostile payloads per topic
through the real decode path into the actors that consume them. Nothing may raise out of the
decoder, no actor may crash, and the arm may only ever be given finite commands within its
limits."""

import asyncio

import pytest

from robotap import topics
from robotap.actors.fuzz_campaign import run_campaign
from robotap.bus import FakeBus
from robotap.bus.payload_fuzz import FUZZED_TOPICS

PER_TOPIC = 10_000


async def test_ten_thousand_hostile_payloads_per_topic_crash_nothing_and_move_nothing_unsafely():
    result = await run_campaign(PER_TOPIC, seed=20261217)
    assert result.payloads == PER_TOPIC * len(FUZZED_TOPICS)
    assert result.crashed == {}
    assert result.unsafe_commands == []
    # Most hostile payloads are refused at the door and counted per topic (the rest are
    # valid messages: dropped fields with defaults, extra fields ignored).
    for key, r in result.topics.items():
        assert r.refused > 0.4 * r.tried and r.refused + r.accepted == r.tried, key
    assert sum(r.refused for r in result.topics.values()) > 0.5 * result.payloads


@pytest.mark.parametrize("depth", [1000, 100_000])
def test_deeply_nested_payloads_are_counted_not_raised(depth):
    bus = FakeBus()

    async def go():
        sub = bus.subscribe(topics.SERVO_COMMAND)
        bus.inject_raw(topics.SERVO_COMMAND, b"\x91" * depth + b"\xc0")
        return sub.poll()

    assert asyncio.run(go()) is None
    assert bus.stats()[topics.SERVO_COMMAND.key].decode_errors == 1
