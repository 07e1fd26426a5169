"""The `[monitor]` table: where the Rerun overlays go. Light: Rerun is not loaded to read it."""

from __future__ import annotations

import ipaddress
from typing import Annotated, Literal

import msgspec


class RerunConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The `[monitor]` table."""

    sink: Literal["file", "serve", "connect", "none"] = "file"
    # file: the recording's path; relative paths are under the run folder.
    path: str = "run.rrd"
    # serve: the gRPC server's address (loopback unless you mean to expose the stream).
    bind_ip: str = "127.0.0.1"
    port: Annotated[int, msgspec.Meta(ge=1, le=65535)] = 9876
    # connect: URL of a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy
    connect: str = ""
    # The camera stream on anything but loopback is the robot's view on the network.
    allow_remote: bool = False
    # Log at most this many camera frames per second (the control loop never waits for Rerun).
    max_image_hz: Annotated[float, msgspec.Meta(gt=0)] = 10.0
    # JPEG-compress images in the recording (smaller files; quality 0-100, 0 = raw).
    jpeg_quality: Annotated[int, msgspec.Meta(ge=0, le=100)] = 85

    def __post_init__(self) -> None:
        try:
            ip = ipaddress.ip_address(self.bind_ip)
        except ValueError:
            raise ValueError(f"bind_ip = {self.bind_ip!r} is not an IP address") from None
        if not ip.is_loopback and not self.allow_remote:
            raise ValueError(f"bind_ip = {self.bind_ip!r} is not a loopback address; set "
                             "monitor.allow_remote = true to serve the camera stream on the "
                             "network")
