"""What every bus offers: typed publish, typed bounded subscriptions, request/reply.

Delivery rules, the same for every implementation:
- decode is validation: a payload that is not valid msgpack of the topic's type is dropped,
  counted in `decode_errors` and logged with the topic; the subscriber never sees it;
- `latest` subscriptions hold one sample (a slow reader gets the newest, older ones count as
  `dropped`); `queue` subscriptions hold up to `depth` and drop the oldest when full;
- samples are handed to the asyncio loop in one hop and read from the loop only;
- subscribers in the publishing process get the message object itself, at once (no encode,
  no copy: it was type-checked at `publish`); other processes get it through the transport.
"""

from __future__ import annotations

import asyncio
import collections
import logging
from abc import ABC, abstractmethod
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import msgspec

from robotap.liveness import parked
from robotap.log_limits import RateLimitedLog
from robotap.topics import Topic

T = TypeVar("T")
log = logging.getLogger("robotap.bus")


@dataclass
class TopicStats:
    """published / received: samples sent / delivered into inboxes; dropped: samples lost to a
    full `queue` inbox (a real loss); superseded: `latest` samples replaced by a newer one
    before the reader got to them (by design); decode_errors: payloads rejected."""

    published: int = 0
    received: int = 0
    dropped: int = 0
    superseded: int = 0
    decode_errors: int = 0
    callback_errors: int = 0  # anything else that went wrong handling a received sample


@dataclass
class _Counters:
    by_key: dict[str, TopicStats] = field(default_factory=dict)

    def of(self, key: str) -> TopicStats:
        stats = self.by_key.get(key)
        if stats is None:
            stats = self.by_key[key] = TopicStats()
        return stats


class SubscriptionClosed(Exception):
    """`recv()` on a subscription that was closed (unsubscribed, or its bus closed): what it
    waited for will never come. An error, not a cancellation: an actor whose input is closed
    under it fails and is restarted by the supervisor, where a CancelledError would have
    ended it silently, as if the run were shutting down."""


class Subscription(Generic[T]):
    """A bounded, typed inbox on the asyncio loop.

    `await sub.recv()` waits for the next sample (`SubscriptionClosed` once the subscription
    is closed and drained); `sub.latest()` returns the newest without waiting (or None);
    `async for msg in sub` iterates until the subscription is closed.
    """

    def __init__(self, topic: Topic[T], stats: TopicStats, loop: asyncio.AbstractEventLoop) -> None:
        self.topic = topic
        self._stats = stats
        self._loop = loop
        self._buf: collections.deque[T] = collections.deque()
        self._depth = 1 if topic.delivery == "latest" else topic.depth
        self._waiter: asyncio.Future[None] | None = None
        self._newest: T | None = None
        self.closed = False

    # Called on the loop thread only.
    def _put(self, msg: T) -> None:
        if self.closed:
            return
        self._stats.received += 1
        if len(self._buf) >= self._depth:
            self._buf.popleft()
            if self.topic.delivery == "latest":
                self._stats.superseded += 1
            else:
                self._stats.dropped += 1
        self._buf.append(msg)
        self._newest = msg
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    async def recv(self) -> T:
        while not self._buf:
            if self.closed:
                raise SubscriptionClosed(f"subscription {self.topic.key} closed")
            self._waiter = self._loop.create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        return self._buf.popleft()

    def poll(self) -> T | None:
        """Next unread sample without waiting, or None."""
        return self._buf.popleft() if self._buf else None

    def latest(self) -> T | None:
        """The newest sample ever received (read or not), or None. Does not consume."""
        return self._newest

    def __aiter__(self) -> Subscription[T]:
        return self

    async def __anext__(self) -> T:
        with parked():  # an actor waiting for its input is idle, not hung
            try:
                return await self.recv()
            except SubscriptionClosed:
                raise StopAsyncIteration from None

    def _close(self) -> None:
        self.closed = True
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)


QueryHandler = Callable[[bytes], Awaitable[msgspec.Struct] | msgspec.Struct]


class Bus(ABC):
    """Typed pub/sub + request/reply under one namespace."""

    def __init__(self, namespace: str) -> None:
        self.namespace = namespace
        self._counters = _Counters()
        self._decoders: dict[type, msgspec.msgpack.Decoder] = {}
        self._encoder = msgspec.msgpack.Encoder()
        self._subs: dict[str, list[Subscription[Any]]] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._warn = RateLimitedLog(log)
        self._taps: list[Callable[[Topic[Any], Any], None]] = []

    def add_tap(self, tap: Callable[[Topic[Any], Any], None]) -> None:
        """Call `tap(topic, msg)` for every message this process publishes or receives from
        another process (the bus log, `robotap.runlog`), on the loop, before delivery."""
        self._taps.append(tap)

    def _tap(self, topic: Topic[Any], msg: Any) -> None:
        for tap in self._taps:
            try:
                tap(topic, msg)
            except Exception as exc:  # noqa: BLE001 - a logger must never break delivery
                self._warn.warn(f"tap:{topic.key}", "bus tap failed on %s: %s: %s",
                                topic.key, type(exc).__name__, exc)

    def _dispatch_remote(self, topic: Topic[T], msg: T) -> None:
        """Deliver a message that came from another process."""
        self._tap(topic, msg)
        self._dispatch(topic, msg)

    def full_key(self, key: str) -> str:
        return f"robotap/{self.namespace}/{key}"

    def _decoder(self, typ: type) -> msgspec.msgpack.Decoder:
        dec = self._decoders.get(typ)
        if dec is None:
            dec = self._decoders[typ] = msgspec.msgpack.Decoder(typ)
        return dec

    def encode(self, msg: msgspec.Struct) -> bytes:
        return self._encoder.encode(msg)

    def decode(self, topic: Topic[T], payload: bytes) -> T:
        """`payload` as a `topic.type` (msgspec.ValidationError / DecodeError if it is not:
        for payloads of our own, e.g. a bus log; bus traffic goes through the counted path)."""
        return self._decoder(topic.type).decode(payload)

    def _decode_or_count(self, topic: Topic[T], payload: bytes | memoryview) -> T | None:
        """The decoded message, or None (counted in `decode_errors`, warned about at most
        once a second per topic) for anything that is not a valid `topic.type`: decoding is
        the schema's whole validation (shapes, dtypes, finiteness, bounds), and nothing a
        peer sends may raise past it (deep nesting included: RecursionError)."""
        try:
            return self._decoder(topic.type).decode(payload)
        except Exception as exc:  # noqa: BLE001 - bus data must never raise into zenoh
            self._counters.of(topic.key).decode_errors += 1
            self._warn.warn(topic.key, "dropped payload on %s: not a valid %s (%s: %s)",
                            self.full_key(topic.key), topic.type.__name__,
                            type(exc).__name__, str(exc)[:200])
            return None

    def _loop_or_running(self) -> asyncio.AbstractEventLoop:
        if self._loop is None:
            self._loop = asyncio.get_running_loop()
        return self._loop

    def subscribe(self, topic: Topic[T]) -> Subscription[T]:
        """A new inbox for `topic` (call from the loop)."""
        loop = self._loop_or_running()
        sub: Subscription[T] = Subscription(topic, self._counters.of(topic.key), loop)
        first = topic.key not in self._subs
        self._subs.setdefault(topic.key, []).append(sub)
        if first:
            self._declare_subscriber(topic)
        return sub

    def unsubscribe(self, sub: Subscription[Any]) -> None:
        """Stop delivering to `sub` (the zenoh subscriber stays declared for the others)."""
        subs = self._subs.get(sub.topic.key, [])
        if sub in subs:
            subs.remove(sub)
        sub._close()

    def _dispatch(self, topic: Topic[T], msg: T) -> None:
        for sub in self._subs.get(topic.key, ()):
            sub._put(msg)

    def publish(self, topic: Topic[T], msg: T) -> None:
        """Send `msg` (must be a `topic.type`). Never blocks the loop. Call from the loop."""
        if type(msg) is not topic.type:
            raise TypeError(f"publish on {topic.key}: got {type(msg).__name__}, "
                            f"topic carries {topic.type.__name__}")
        self._counters.of(topic.key).published += 1
        if self._taps:
            self._tap(topic, msg)
        self._deliver_local(topic, msg)
        self._put(topic, msg)

    def _deliver_local(self, topic: Topic[T], msg: T) -> None:
        self._dispatch(topic, msg)

    def stats(self) -> dict[str, TopicStats]:
        return dict(self._counters.by_key)

    @abstractmethod
    def _declare_subscriber(self, topic: Topic[Any]) -> None: ...

    @abstractmethod
    def _put(self, topic: Topic[Any], msg: Any) -> None:
        """Send `msg` to the subscribers of other processes (encode only if there are any)."""

    @abstractmethod
    def serve(self, key: str, handler: QueryHandler) -> None:
        """Answer queries on `key` with `handler(request_payload) -> Struct` (run on the loop)."""

    @abstractmethod
    async def query(self, key: str, reply_type: type[T], *, payload: bytes = b"",
                    timeout_s: float = 1.0) -> list[T]:
        """Ask every server of `key`; returns the decoded replies that arrived in time."""

    @abstractmethod
    async def close(self) -> None:
        """Undeclare everything and close; idempotent."""

    def _close_subscriptions(self) -> None:
        for subs in self._subs.values():
            for sub in subs:
                sub._close()
        self._subs.clear()

    async def __aenter__(self) -> Bus:
        self._loop_or_running()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()
