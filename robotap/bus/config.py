"""Bus configuration (the `[bus]` table of a runtime config)."""

from __future__ import annotations

import ipaddress
import re
from typing import Annotated, Literal

import msgspec

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic)/(\[[0-9a-fA-F:]+\]|[A-Za-z0-9.\-]+):(\d{1,5})$")
_NAMESPACE = re.compile(r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")


class BusConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """How this process joins the zenoh network.

    Never the zenoh default config (it listens on every interface and multicasts): mode is
    explicit, multicast scouting is off, and endpoints are explicit, loopback unless
    `allow_remote` says otherwise. With no endpoints at all, actors in this one process
    still talk to each other through the session.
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
                if field == "listen" and not self.allow_remote and not _is_loopback(match.group(2)):
                    raise ValueError(
                        f"listen[{i}] = {ep!r} is not a loopback address; set "
                        "bus.allow_remote = true to expose topics on the network"
                    )


def _is_loopback(host: str) -> bool:
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
