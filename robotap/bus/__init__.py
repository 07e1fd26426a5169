"""The message bus: one async interface (`Bus`), two implementations (`ZenohBus`, `FakeBus`).

`ZenohBus` is loaded on first use: reading a `[bus]` config does not load zenoh."""

from __future__ import annotations

from typing import Any

from robotap.bus.base import Bus, Subscription, SubscriptionClosed, TopicStats
from robotap.bus.config import BusConfig
from robotap.bus.fake import FakeBus

__all__ = ["Bus", "BusConfig", "FakeBus", "Subscription", "SubscriptionClosed", "TopicStats", "ZenohBus"]


def __getattr__(name: str) -> Any:
    if name == "ZenohBus":
        from robotap.bus.zenoh_bus import ZenohBus

        return ZenohBus
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
