"""`FakeBus`: the in-memory bus for actor unit tests.

It runs the real encode -> decode path (so decode-as-validation is exercised), delivers on the
loop immediately, and remembers everything published so tests can assert on it.
"""

from __future__ import annotations

import inspect
from typing import Any, TypeVar

from robotap.bus.base import Bus, QueryHandler
from robotap.topics import Topic

T = TypeVar("T")


class FakeBus(Bus):
    def __init__(self, namespace: str = "test") -> None:
        super().__init__(namespace)
        self._topics: dict[str, Topic[Any]] = {}
        self._sent: dict[str, list[Any]] = {}
        self._handlers: dict[str, QueryHandler] = {}
        self.closed = False

    def _declare_subscriber(self, topic: Topic[Any]) -> None:
        self._topics[topic.key] = topic

    def _deliver_local(self, topic: Topic[Any], msg: Any) -> None:
        # The fake bus runs every message through encode -> decode, so actor unit tests also
        # exercise decode-as-validation of what the actor publishes.
        self._deliver(topic.key, self.encode(msg))

    def _put(self, topic: Topic[Any], msg: Any) -> None:
        pass  # no other processes

    def _deliver(self, key: str, payload: bytes) -> None:
        topic = self._topics.get(key)
        if topic is None:
            return
        msg = self._decode_or_count(topic, payload)
        if msg is not None:
            self._dispatch(topic, msg)

    def publish(self, topic: Topic[T], msg: T) -> None:
        super().publish(topic, msg)
        self._sent.setdefault(topic.key, []).append(msg)

    def inject_raw(self, topic: Topic[Any], payload: bytes) -> None:
        """Deliver raw bytes as if a remote peer had sent them (for malformed-payload tests)."""
        self._loop_or_running()
        self._topics.setdefault(topic.key, topic) if topic.key in self._subs else None
        self._deliver(topic.key, payload)

    def sent(self, topic: Topic[T]) -> list[T]:
        """Every message published on `topic` so far, in order."""
        return list(self._sent.get(topic.key, []))

    def serve(self, key: str, handler: QueryHandler) -> None:
        self._handlers[key] = handler

    async def query(self, key: str, reply_type: type[T], *, payload: bytes = b"",
                    timeout_s: float = 1.0) -> list[T]:
        handler = self._handlers.get(key)
        if handler is None:
            return []
        reply = handler(payload)
        if inspect.isawaitable(reply):
            reply = await reply
        return [self._decoder(reply_type).decode(self.encode(reply))]

    async def close(self) -> None:
        self._close_subscriptions()
        self.closed = True
