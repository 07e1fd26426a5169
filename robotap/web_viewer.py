"""Rerun's web viewer, served by a `rerun --serve-web` child process bound to one address.

The SDK's own `serve_web_viewer` cannot be told which address to listen on; the `rerun` CLI
can (`--bind`), so robotap runs it as a child: it hosts the web viewer over HTTP and a gRPC
proxy that the monitor logs into (`monitor.sink = "web"`), or it serves recordings
(`robotap-view`). The address is loopback unless `allow_remote` says otherwise, the same rule
as the bus (robotap/monitor_config.py checks it). Open `WebViewer.url` in a browser.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from dataclasses import dataclass
from pathlib import Path


def free_port(bind_ip: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((bind_ip, 0))
        return s.getsockname()[1]


def rerun_executable() -> str:
    """The `rerun` CLI of this environment (beside the Python that runs robotap)."""
    here = Path(sys.executable).parent / "rerun"
    found = str(here) if here.exists() else shutil.which("rerun")
    if not found:
        raise FileNotFoundError("the `rerun` command (rerun-sdk) is not installed")
    return found


@dataclass
class WebViewer:
    """A running `rerun --serve-web`: `url` for the browser, `grpc_url` for a GrpcSink."""

    process: subprocess.Popen
    bind_ip: str
    web_port: int
    grpc_port: int

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://{self.bind_ip}:{self.grpc_port}/proxy"

    @property
    def url(self) -> str:
        return f"http://{self.bind_ip}:{self.web_port}/?url={urllib.parse.quote(self.grpc_url)}"

    def close(self) -> None:
        """Stop the server and everything it started: the `rerun` entry point runs the viewer
        binary as a child, so the whole process group goes (terminating only the parent left
        the binary serving, at half a core, after the run)."""
        for sig, wait_s in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            try:
                os.killpg(self.process.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.process.wait(wait_s)
            except subprocess.TimeoutExpired:
                continue
            # The leader is gone; its children may not be yet.
            try:
                os.killpg(self.process.pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.1)


def serve_web(bind_ip: str = "127.0.0.1", web_port: int = 0, grpc_port: int = 0,
              files: list[Path] = (), timeout_s: float = 30.0) -> WebViewer:
    """Start `rerun --serve-web` on `bind_ip` (ports 0: free ones) serving `files` (.rrd) or,
    with none, a gRPC proxy to log into; returns once the web page answers."""
    web_port = web_port or free_port(bind_ip)
    grpc_port = grpc_port or free_port(bind_ip)
    env = {**os.environ, "RERUN_ANALYTICS": "0"}  # nothing leaves this machine
    cmd = [rerun_executable(), "--serve-web", "--bind", bind_ip, "--port", str(grpc_port),
           "--web-viewer-port", str(web_port), *[str(f) for f in files]]
    # Its own process group, so that `close` can stop the binary the entry point spawns.
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env,
                            start_new_session=True)
    viewer = WebViewer(proc, bind_ip, web_port, grpc_port)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            err = proc.stderr.read().decode(errors="replace")[-2000:] if proc.stderr else ""
            raise RuntimeError(f"rerun --serve-web exited ({proc.returncode}): {err}")
        try:
            with urllib.request.urlopen(f"http://{bind_ip}:{web_port}/", timeout=1.0) as r:
                if r.status == 200:
                    return viewer
        except OSError:
            time.sleep(0.2)
    viewer.close()
    raise RuntimeError(f"rerun --serve-web did not answer on {bind_ip}:{web_port} within "
                       f"{timeout_s:g} s")
