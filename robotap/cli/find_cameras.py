"""`robotap-find-cameras`: list the cameras connected to this machine, with what to put in a
config to use each one.

    robotap-find-cameras [--probe] [--json]

- V4L2 devices (UVC webcams, many industrial USB cameras): /dev/videoN with the driver's
  name, the stable /dev/v4l/by-id/ link (use that in configs: N changes across reboots)
  and, with `--probe`, the default size and fps OpenCV gets from it.
- Basler cameras, when pypylon (the `basler` extra) is installed: model and serial
  (`PYLON_CAMEMU=1` adds pylon's emulated camera).

Exit status 0 if at least one camera was found, 1 if none.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path


@dataclass
class FoundCamera:
    backend: str  # "opencv" or "basler"
    source: str  # what goes into the config: device path, by-id link, or serial
    name: str
    details: dict[str, str] = field(default_factory=dict)


SYS_ROOT = Path("/sys/class/video4linux")
DEV_ROOT = Path("/dev")


def find_v4l2(sys_root: Path | None = None, dev_root: Path | None = None,
              probe: bool = False) -> list[FoundCamera]:
    """V4L2 capture nodes. A UVC camera registers two nodes (video + metadata); only the
    one with index 0 delivers images, so the others are left out."""
    sys_root = SYS_ROOT if sys_root is None else sys_root
    dev_root = DEV_ROOT if dev_root is None else dev_root
    by_id: dict[str, str] = {}
    links = dev_root / "v4l" / "by-id"
    if links.is_dir():
        for link in sorted(links.iterdir()):
            by_id[link.resolve().name] = str(link)
    found = []
    if not sys_root.is_dir():
        return found
    for node in sorted(sys_root.iterdir(), key=lambda p: _number(p.name)):
        if not node.name.startswith("video"):
            continue
        index = _read(node / "index")
        if index not in ("", "0"):
            continue
        path = dev_root / node.name
        name = _read(node / "name") or "unknown"
        source = by_id.get(node.name, str(path))
        details = {"device": str(path)}
        if node.name in by_id:
            details["by_id"] = by_id[node.name]
        if probe:
            details.update(_probe(str(path)))
        found.append(FoundCamera("opencv", source, name, details))
    return found


def find_basler() -> list[FoundCamera]:
    try:
        from robotap.drivers.basler.camera import list_basler_cameras
        cameras = list_basler_cameras()
    except Exception as e:  # pypylon present but its transport layers failed
        print(f"basler: cannot enumerate ({e})", file=sys.stderr)
        return []
    return [FoundCamera("basler", c["serial"], c["model"], {"class": c["class"],
                                                              "name": c["name"]})
            for c in cameras]


def _probe(path: str) -> dict[str, str]:
    import cv2

    cap = cv2.VideoCapture(path, cv2.CAP_V4L2)
    try:
        if not cap.isOpened():
            return {"probe": "cannot open (in use? permissions: group video)"}
        ok, _ = cap.read()
        return {"size": f"{int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))}x"
                        f"{int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))}",
                "fps": f"{cap.get(cv2.CAP_PROP_FPS):g}",
                "grab": "ok" if ok else "failed"}
    finally:
        cap.release()


def _read(path: Path) -> str:
    try:
        return path.read_text().strip()
    except OSError:
        return ""


def _number(name: str) -> int:
    digits = "".join(ch for ch in name if ch.isdigit())
    return int(digits) if digits else -1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="robotap-find-cameras", description=__doc__.split(
        "\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--probe", action="store_true",
                        help="open each V4L2 device and report its default size and fps")
    parser.add_argument("--json", action="store_true", help="one JSON list on stdout")
    args = parser.parse_args(argv)
    cameras = find_v4l2(probe=args.probe) + find_basler()
    if args.json:
        print(json.dumps([asdict(c) for c in cameras], indent=2))
    elif not cameras:
        print("no cameras found (V4L2: no /dev/video* capture node; Basler: "
              + ("none connected" if _has_pypylon() else "pypylon not installed") + ")")
    else:
        for c in cameras:
            extra = ", ".join(f"{k}={v}" for k, v in c.details.items())
            key = "source" if c.backend == "opencv" else "serial"
            print(f"[{c.backend}] {c.name}: {key} = {c.source!r}  ({extra})")
    return 0 if cameras else 1


def _has_pypylon() -> bool:
    try:
        import pypylon  # noqa: F401
    except ImportError:
        return False
    return True


if __name__ == "__main__":
    sys.exit(main())
