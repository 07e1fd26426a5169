"""`robotap-view`: a demo, a plan and a run's recording served by Rerun's web viewer on
127.0.0.1 only, and shown in a real browser (Debian's Chromium driven by Playwright, over
SwiftShader) where one is installed: the screenshot must hold the camera panel's image."""

import os
import re
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from robotap.demo_format import Demo, make_metadata, write_demo

REPO = Path(__file__).resolve().parents[2]


def _demo(tmp_path: Path) -> Path:
    t = 30
    rng = np.random.default_rng(0)
    frames = np.zeros((t, 120, 160, 3), np.uint8)
    frames[:, 30:90, 40:120] = (220, 40, 40)  # a red block on black: easy to find on screen
    meta = make_metadata(
        task="view", control_hz=10.0, timestamps_ns=np.arange(t) * 100_000_000,
        ee_pose=np.tile([0, 0, 0.3, 1, 0, 0, 0], (t, 1)), ee_velocity=np.zeros((t, 6)),
        gripper_opening=np.linspace(1, 0, t), gripper_width=np.linspace(0.085, 0, t),
        wrench=rng.normal(size=(t, 6)))
    return write_demo(tmp_path / "view_0000.npz", Demo(meta, frames))


def _serve(path: Path, *extra: str):
    p = subprocess.Popen([sys.executable, "-m", "robotap.cli.view", str(path), *extra],
                         cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    line = p.stdout.readline()
    match = re.search(r"open (http://127\.0\.0\.1:(\d+)/\?url=\S+)", line)
    assert match, line + (p.stdout.read() if p.poll() is not None else "")
    return p, match.group(1), int(match.group(2))


def _rerun_servers() -> set[int]:
    out = subprocess.run(["pgrep", "-f", "rerun --serve-web"], capture_output=True, text=True)
    return {int(x) for x in out.stdout.split()}


def test_a_demo_is_served_on_loopback_only(tmp_path):
    before = _rerun_servers()
    p, url, port = _serve(_demo(tmp_path), "--seconds", "20")
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            assert r.status == 200 and b"Rerun" in r.read()
        # Not reachable on any other address of this host.
        other = socket.gethostbyname(socket.gethostname())
        if not other.startswith("127."):
            with pytest.raises(OSError), socket.create_connection((other, port), timeout=1):
                pass
    finally:
        p.terminate()
        p.wait(10)
    # Stopping robotap-view stops the server it started (the rerun binary included).
    for _ in range(50):
        if not (_rerun_servers() - before):
            break
        time.sleep(0.1)
    assert not (_rerun_servers() - before), "rerun --serve-web left running"


def test_remote_binding_needs_allow_remote(tmp_path):
    r = subprocess.run([sys.executable, "-m", "robotap.cli.view", str(_demo(tmp_path)),
                        "--bind", "0.0.0.0"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not a loopback address" in r.stderr


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("chromium") is None,
                    reason="no Chromium here (apt-get install chromium; pip install playwright)")
def test_the_camera_panel_shows_in_a_real_browser(tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api",
                                   reason="pip install playwright (uses Debian's chromium)")
    p, url, _ = _serve(_demo(tmp_path), "--seconds", "120")
    shot = tmp_path / "viewer.png"
    try:
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=shutil.which("chromium"),
                args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox"])
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(url)
            # The wasm viewer takes 20-30 s over SwiftShader; wait for the red block.
            found = False
            for _ in range(45):
                time.sleep(2)
                page.screenshot(path=str(shot))
                import cv2
                img = cv2.imread(str(shot))[..., ::-1].astype(int)
                red = (img[..., 0] > 180) & (img[..., 1] < 90) & (img[..., 2] < 90)
                if red.sum() > 2000:
                    found = True
                    break
            browser.close()
        assert found, f"no camera image in {shot}"
    finally:
        p.terminate()
        p.wait(10)
    assert os.path.getsize(shot) > 10_000


def test_the_monitor_web_sink_serves_the_live_stream_on_loopback(tmp_path):
    from robotap.monitor_config import RerunConfig
    from robotap.rerun_view import RerunLog
    from robotap.web_viewer import free_port

    log = RerunLog(RerunConfig(sink="web", port=free_port(), web_port=0), tmp_path)
    try:
        assert log.viewer.url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(log.viewer.url, timeout=5) as r:
            assert r.status == 200
        log.at(1_000_000_000, 0)
        log.image(np.zeros((12, 16, 3), np.uint8))
    finally:
        log.close()
    assert log.viewer.process.poll() is not None  # the child goes with the monitor
    assert not _live_in_group(log.viewer.process.pid)  # and so does everything it started


def _live_in_group(pgid: int) -> list[int]:
    """Processes of group `pgid` still running (zombies, already dead, do not count)."""
    live = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            live.append(int(stat.parent.name))
    return live
