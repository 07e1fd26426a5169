"""The `[monitor]` table: where the Rerun overlays go. Light: Rerun is not loaded to read it."""

from __future__ import annotations

import ipaddress
from typing import Annotated, Literal

import msgspec


def check_bind_ip(bind_ip: str, allow_remote: bool) -> None:
    """ValueError unless `bind_ip` is an IP address, and a loopback one or `allow_remote`."""
    try:
        ip = ipaddress.ip_address(bind_ip)
    except ValueError:
        raise ValueError(f"bind_ip = {bind_ip!r} is not an IP address") from None
    if not ip.is_loopback and not allow_remote:
        raise ValueError(f"bind_ip = {bind_ip!r} is not a loopback address; set "
                         "monitor.allow_remote = true to serve the camera stream on the "
                         "network")


class RerunConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The `[monitor]` table."""

    # web: Rerun's web viewer and its gRPC proxy served by a `rerun --serve-web` child on
    # bind_ip (robotap/web_viewer.py); the run prints the URL to open in a browser.
    sink: Literal["file", "serve", "connect", "web", "none"] = "file"
    # file: the recording's path; relative paths are under the run folder.
    path: str = "run.rrd"
    # serve: the gRPC server's address (loopback unless you mean to expose the stream).
    bind_ip: str = "127.0.0.1"
    port: Annotated[int, msgspec.Meta(ge=1, le=65535)] = 9876
    # web: the web viewer's HTTP port (0: a free one); the gRPC proxy is `port`.
    web_port: Annotated[int, msgspec.Meta(ge=0, le=65535)] = 9090
    # connect: URL of a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy
    connect: str = ""
    # The camera stream on anything but loopback is the robot's view on the network.
    allow_remote: bool = False
    # Log at most this many camera frames per second (the control loop never waits for Rerun).
    max_image_hz: Annotated[float, msgspec.Meta(gt=0)] = 10.0
    # JPEG-compress images in the recording (smaller files; quality 0-100, 0 = raw).
    jpeg_quality: Annotated[int, msgspec.Meta(ge=0, le=100)] = 85

    def __post_init__(self) -> None:
        check_bind_ip(self.bind_ip, self.allow_remote)
