"""robotap-find-cameras on a fake sysfs/dev tree (and the pylon emulation where installed)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from robotap.cli import find_cameras


def fake_tree(tmp_path: Path) -> tuple[Path, Path]:
    sys_root, dev = tmp_path / "sys", tmp_path / "dev"
    for n, name, index in ((0, "USB Camera: HD Webcam", "0"), (1, "USB Camera: HD Webcam", "1"),
                           (2, "daA1280 UVC", "0")):
        node = sys_root / f"video{n}"
        node.mkdir(parents=True)
        (node / "name").write_text(name + "\n")
        (node / "index").write_text(index + "\n")
        (dev / f"video{n}").parent.mkdir(parents=True, exist_ok=True)
        (dev / f"video{n}").write_text("")
    links = dev / "v4l" / "by-id"
    links.mkdir(parents=True)
    os.symlink(dev / "video0", links / "usb-Generic_HD_Webcam-video-index0")
    return sys_root, dev


def test_lists_capture_nodes_with_stable_links(tmp_path: Path) -> None:
    sys_root, dev = fake_tree(tmp_path)
    found = find_cameras.find_v4l2(sys_root, dev)
    assert [c.name for c in found] == ["USB Camera: HD Webcam", "daA1280 UVC"]  # video1: metadata
    assert found[0].source.endswith("by-id/usb-Generic_HD_Webcam-video-index0")
    assert found[0].details["device"] == str(dev / "video0")
    assert found[1].source == str(dev / "video2")
    assert find_cameras.find_v4l2(tmp_path / "absent", dev) == []


def test_main_prints_what_it_found_and_the_exit_status(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    sys_root, dev = fake_tree(tmp_path)
    monkeypatch.setattr(find_cameras, "find_basler", lambda: [])
    monkeypatch.setattr(find_cameras, "SYS_ROOT", sys_root)
    monkeypatch.setattr(find_cameras, "DEV_ROOT", dev)
    assert find_cameras.main(["--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [c["source"] for c in listed] == [
        str(dev / "v4l/by-id/usb-Generic_HD_Webcam-video-index0"), str(dev / "video2")]
    assert find_cameras.main([]) == 0
    assert "[opencv] daA1280 UVC: source = " in capsys.readouterr().out
    monkeypatch.setattr(find_cameras, "SYS_ROOT", tmp_path / "none")
    assert find_cameras.main([]) == 1
    assert "no cameras found" in capsys.readouterr().out


@pytest.mark.filterwarnings("ignore:builtin type .* has no __module__")
def test_lists_the_emulated_basler_camera(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PYLON_CAMEMU", "1")
    pytest.importorskip("pypylon")
    found = find_cameras.find_basler()
    if not found:
        pytest.skip("pylon camera emulation not available")
    assert found[0].backend == "basler" and found[0].source == "0815-0000"
