"""`ZenohBus`: the bus over eclipse-zenoh 1.x.

zenoh runs subscriber and queryable callbacks on its own threads. A callback copies the
payload out of zenoh once (`ZBytes.to_bytes`), decodes it there (zero-copy views into those
bytes), and hands the decoded message to the asyncio loop with one `call_soon_threadsafe`:
the only hop. Sessions are always closed (`close()` or `async with`): a callback subscriber
on an unclosed session keeps the process from exiting.
"""

from __future__ import annotations

import asyncio
import inspect
import json
import logging
from pathlib import Path
from typing import Any, TypeVar

import zenoh

from robotap.bus.base import Bus, QueryHandler
from robotap.bus.config import BusConfig
from robotap.topics import Topic

T = TypeVar("T")
log = logging.getLogger("robotap.bus.zenoh")


_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                 "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]


def _readable(path: str, what: str) -> Path:
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"bus.{what} = {path!r}: no such file")
    return p


def access_control(cfg: BusConfig) -> dict | None:
    """zenoh's `access_control` section for `cfg.access`: deny by default; the publishers may
    do anything under this robot's keys, the readers only subscribe and receive. Identities
    are certificate common names (with `[bus.tls]`) and users (with `[bus.auth]`)."""
    if cfg.access is None:
        return None
    if cfg.tls is None and not cfg.listen:
        # zenoh's user/password check runs on the accepting side only: a process that only
        # connects never learns its peers' users, and rules naming them would deny it
        # everything. The processes others connect to (the robot side) enforce the rules.
        return None
    keys = [f"robotap/{cfg.namespace}/**"]
    subjects, publishers, readers = [], [], []
    for kind, field in (("cert", "cert_common_names"), ("user", "usernames")):
        if (kind == "cert" and cfg.tls is None) or (kind == "user" and cfg.auth is None):
            continue
        for role, names, ids in (("publishers", cfg.access.publishers, publishers),
                                 ("readers", cfg.access.readers, readers)):
            if names:
                subjects.append({"id": f"{role}-{kind}", field: list(names)})
                ids.append(f"{role}-{kind}")
    rules = [
        {"id": "publish", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": _ALL_MESSAGES, "key_exprs": keys},
        {"id": "subscribe", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber"], "key_exprs": keys},
        {"id": "deliver", "permission": "allow", "flows": ["egress"], "messages": ["put"],
         "key_exprs": keys},
    ]
    policies = [{"rules": ["publish"], "subjects": publishers}]
    if readers:
        policies.append({"rules": ["subscribe", "deliver"], "subjects": readers})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def zenoh_config(cfg: BusConfig) -> zenoh.Config:
    """The explicit zenoh config for `cfg`: never zenoh's defaults (all interfaces + multicast).
    Raises ValueError naming the setting when a TLS or password file cannot be read."""
    zc = zenoh.Config()
    zc.insert_json5("mode", json.dumps(cfg.mode))
    zc.insert_json5("scouting/multicast/enabled", "false")
    zc.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    zc.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    if cfg.mode == "client" and not cfg.connect:
        raise ValueError("bus.mode = 'client' needs at least one bus.connect endpoint")
    if cfg.tls is not None:
        ca = _readable(cfg.tls.root_ca_certificate, "tls.root_ca_certificate")
        cert = _readable(cfg.tls.certificate, "tls.certificate")
        key = _readable(cfg.tls.private_key, "tls.private_key")
        zc.insert_json5("transport/link/tls", json.dumps({
            "root_ca_certificate": str(ca), "enable_mtls": cfg.tls.mutual,
            "listen_certificate": str(cert), "listen_private_key": str(key),
            "connect_certificate": str(cert), "connect_private_key": str(key),
            "verify_name_on_connect": True}))
    if cfg.auth is not None:
        try:
            password = _readable(cfg.auth.password_file, "auth.password_file").read_text(
                ).splitlines()[0].strip()
        except (OSError, UnicodeDecodeError, IndexError) as exc:
            raise ValueError(f"bus.auth.password_file = {cfg.auth.password_file!r}: cannot "
                             f"read a password from it ({exc})") from None
        auth = {"user": cfg.auth.user, "password": password}
        if cfg.auth.dictionary_file:
            auth["dictionary_file"] = str(_readable(cfg.auth.dictionary_file,
                                                    "auth.dictionary_file"))
        zc.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    acl = access_control(cfg)
    if acl is not None:
        zc.insert_json5("access_control", json.dumps(acl))
    return zc


class ZenohBus(Bus):
    def __init__(self, session: zenoh.Session, cfg: BusConfig) -> None:
        super().__init__(cfg.namespace)
        self.cfg = cfg
        self._session = session
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._zsubs: list[zenoh.Subscriber] = []
        self._queryables: list[zenoh.Queryable] = []
        self._closed = False

    @classmethod
    async def open(cls, cfg: BusConfig) -> ZenohBus:
        try:
            zc = zenoh_config(cfg)
        except ValueError as exc:
            raise RuntimeError(f"cannot configure the zenoh session: {exc}") from None
        try:
            session = await asyncio.to_thread(zenoh.open, zc)
        except zenoh.ZError as exc:
            raise RuntimeError(
                f"cannot open zenoh session (mode={cfg.mode}, listen={cfg.listen}, "
                f"connect={cfg.connect}): {exc}"
            ) from exc
        bus = cls(session, cfg)
        bus._loop_or_running()
        return bus

    def zid(self) -> str:
        return str(self._session.zid())

    def peers(self) -> list[str]:
        return [str(z) for z in self._session.info.peers_zid()]

    def _declare_subscriber(self, topic: Topic[Any]) -> None:
        loop = self._loop_or_running()
        dispatch = self._dispatch_remote
        decode = self._decode_or_count

        stats = self._counters.of(topic.key)
        warn = self._warn

        def on_sample(sample: zenoh.Sample) -> None:
            # Runs on a zenoh thread: an exception here would only print a traceback and
            # lose the sample uncounted, so every one is caught and counted.
            try:
                msg = decode(topic, sample.payload.to_bytes())
                if msg is None:
                    return
                loop.call_soon_threadsafe(dispatch, topic, msg)
            except RuntimeError as exc:
                if loop.is_closed():  # the process is shutting down
                    return
                stats.callback_errors += 1
                warn.warn(f"cb:{topic.key}", "sample on %s lost: %s", topic.key, exc)
            except Exception as exc:  # noqa: BLE001
                stats.callback_errors += 1
                warn.warn(f"cb:{topic.key}", "sample on %s lost: %s: %s", topic.key,
                          type(exc).__name__, exc)

        # Remote origin only: this process's own messages were delivered at publish time.
        self._zsubs.append(self._session.declare_subscriber(
            self.full_key(topic.key), on_sample, allowed_origin=zenoh.Locality.REMOTE))

    def _publisher(self, topic: Topic[Any]) -> zenoh.Publisher:
        pub = self._publishers.get(topic.key)
        if pub is None:
            # Sensors may drop under congestion (a newer sample follows); events may not.
            congestion = (zenoh.CongestionControl.DROP if topic.delivery == "latest"
                          else zenoh.CongestionControl.BLOCK)
            pub = self._session.declare_publisher(
                self.full_key(topic.key), congestion_control=congestion, express=True,
                allowed_destination=zenoh.Locality.REMOTE)
            self._publishers[topic.key] = pub
        return pub

    def _put(self, topic: Topic[Any], msg: Any) -> None:
        if self._closed:
            raise RuntimeError(f"publish on {topic.key} after the bus was closed")
        pub = self._publisher(topic)
        # Encoding a frame costs a copy; skip it when no other process listens (~1 us check).
        if pub.matching_status.matching:
            pub.put(self.encode(msg))

    def serve(self, key: str, handler: QueryHandler) -> None:
        loop = self._loop_or_running()

        async def answer(request: bytes) -> bytes:
            reply = handler(request)
            if inspect.isawaitable(reply):
                reply = await reply
            return self.encode(reply)

        def on_query(query: zenoh.Query) -> None:
            request = query.payload.to_bytes() if query.payload is not None else b""
            try:
                fut = asyncio.run_coroutine_threadsafe(answer(request), loop)
                query.reply(query.key_expr, fut.result(timeout=5.0))
            except Exception as exc:  # a failing handler must not kill zenoh's thread
                log.warning("query on %s failed: %s", key, exc)
                query.reply_err(str(exc).encode())

        self._queryables.append(
            self._session.declare_queryable(self.full_key(key), on_query))

    async def query(self, key: str, reply_type: type[T], *, payload: bytes = b"",
                    timeout_s: float = 1.0) -> list[T]:
        def blocking() -> list[bytes]:
            out = []
            replies = self._session.get(self.full_key(key), payload=payload or None,
                                        timeout=timeout_s)
            for reply in replies:
                if reply.ok is not None:
                    out.append(reply.ok.payload.to_bytes())
            return out

        raw = await asyncio.to_thread(blocking)
        dec = self._decoder(reply_type)
        return [dec.decode(r) for r in raw]

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._close_subscriptions()

        def blocking() -> None:
            for ent in [*self._zsubs, *self._queryables, *self._publishers.values()]:
                try:
                    ent.undeclare()
                except zenoh.ZError:
                    pass
            self._session.close()

        await asyncio.to_thread(blocking)
