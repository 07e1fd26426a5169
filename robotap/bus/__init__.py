"""The message bus: one async interface (`Bus`), two implementations (`ZenohBus`, `FakeBus`)."""

from robotap.bus.base import Bus, Subscription, TopicStats
from robotap.bus.config import BusConfig
from robotap.bus.fake import FakeBus
from robotap.bus.zenoh_bus import ZenohBus

__all__ = ["Bus", "BusConfig", "FakeBus", "Subscription", "TopicStats", "ZenohBus"]
