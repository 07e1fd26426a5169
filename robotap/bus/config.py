"""Bus configuration (the `[bus]` table of a runtime config)."""

from __future__ import annotations

import ipaddress
import re
from typing import Annotated, Literal

import msgspec

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic)/(\[[0-9a-fA-F:]+\]|[A-Za-z0-9.\-]+):(\d{1,5})$")
_NAMESPACE = re.compile(r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")


_Name = Annotated[str, msgspec.Meta(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.@\-]+$")]


class BusTls(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[bus.tls]`: zenoh's TLS links (endpoints `tls/HOST:PORT`), PEM files.

    root_ca_certificate: the CA that signs every robotap process's certificate;
    certificate, private_key: this process's (its common name is its identity in
    `[bus.access]`); mutual: require the peer's certificate too (mTLS; needed for access
    control by certificate). docs/security.md shows how to make them with openssl."""

    root_ca_certificate: str
    certificate: str
    private_key: str
    mutual: bool = True


class BusAuth(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[bus.auth]`: zenoh's user/password authentication.

    user: this process's identity; password_file: a file whose first line is its password
    (kept out of the config, readable by its owner only); dictionary_file: on the processes
    others connect to, the `user:password` lines of every identity allowed to join."""

    user: _Name
    password_file: str
    dictionary_file: str = ""


class BusAccess(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[bus.access]`: zenoh access control on this session's links (ingress and egress).

    publishers: identities (certificate common names and/or auth users) that may publish on
        this robot's topics: the runtime's own processes. Everything an actor consumes can
        move the arm (frames steer the tracker, tracks the servo, stops and heartbeats the
        watchdog), so no other peer publishes anything.
    readers: identities that may only subscribe (a viewer, a logger in another room).
    Messages from anyone else, and anything but these, are denied."""

    publishers: list[_Name]
    readers: list[_Name] = []

    def __post_init__(self) -> None:
        if not self.publishers:
            raise ValueError("access.publishers must name at least one identity")


class BusConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """How this process joins the zenoh network.

    Never the zenoh default config (it listens on every interface and multicasts): mode is
    explicit, multicast scouting is off, and endpoints are explicit, loopback unless
    `allow_remote` says otherwise. With no endpoints at all, actors in this one process
    still talk to each other through the session. A bus on the network (`allow_remote`)
    must be TLS with mutual authentication and access control: only the runtime's own
    identities may publish (docs/security.md).
    """

    backend: Literal["zenoh", "fake"] = "zenoh"
    mode: Literal["peer", "client", "router"] = "peer"
    # e.g. ["tcp/127.0.0.1:7447"]; other processes connect to these.
    listen: list[str] = []
    connect: list[str] = []
    # Prefix of every key: robotap/<namespace>/<topic>. One namespace per robot.
    namespace: Annotated[str, msgspec.Meta(min_length=1)] = "sim"
    # Listening on a non-loopback address exposes the robot's topics to the network.
    allow_remote: bool = False
    tls: BusTls | None = None
    auth: BusAuth | None = None
    access: BusAccess | None = None

    def __post_init__(self) -> None:
        if not _NAMESPACE.match(self.namespace):
            raise ValueError(f"namespace {self.namespace!r}: letters, digits, _ - and / only")
        for field in ("listen", "connect"):
            for i, ep in enumerate(getattr(self, field)):
                match = _ENDPOINT.match(ep)
                if not match:
                    raise ValueError(
                        f"{field}[{i}] = {ep!r}: expected PROTO/HOST:PORT, e.g. tcp/127.0.0.1:7447"
                    )
                port = int(match.group(3))
                if port > 65535:
                    raise ValueError(f"{field}[{i}] = {ep!r}: port {port} > 65535")
                if not self.allow_remote and not _is_loopback(match.group(2)):
                    what = ("expose topics on the network" if field == "listen"
                            else "join a bus on the network")
                    raise ValueError(
                        f"{field}[{i}] = {ep!r} is not a loopback address; set "
                        f"bus.allow_remote = true to {what}"
                    )
        if self.allow_remote:
            missing = [what for what, ok in (
                ("[bus.tls] with mutual = true", self.tls is not None and self.tls.mutual),
                ("[bus.access]", self.access is not None)) if not ok]
            if missing:
                raise ValueError(f"allow_remote = true needs {' and '.join(missing)}: on a "
                                 "network only authenticated robotap processes may publish")
            plain = [ep for ep in (*self.listen, *self.connect) if not ep.startswith("tls/")]
            if plain:
                raise ValueError(f"allow_remote = true: every endpoint must be tls/...; got "
                                 f"{plain}")
        if self.access is not None and self.tls is None and self.auth is None:
            raise ValueError("[bus.access] needs identities: set [bus.tls] (certificate names) "
                             "or [bus.auth] (users)")
        if (self.access is not None and self.tls is None and self.auth is not None
                and not self.auth.dictionary_file):
            raise ValueError("[bus.access] with [bus.auth] needs auth.dictionary_file: this "
                             "process must verify its peers' users to apply the rules")
        if self.mode == "client" and not self.connect:
            raise ValueError("mode = 'client' needs at least one connect endpoint (a router "
                             "or peer to join), e.g. connect = [\"tcp/127.0.0.1:7447\"]")


def _is_loopback(host: str) -> bool:
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
