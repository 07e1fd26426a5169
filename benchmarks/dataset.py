"""LeRobotDataset export and import of a demo folder, per frame storage: size on disk, time,
whether the round trip is exact, and the PSNR of the frames read back.

    robotap-bench dataset [--demos demos/pick_place] [--codecs png,h264-lossless,av1,h264]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from robotap.demo_format import list_demos, read_demo
from robotap.lerobot_dataset import demo_bytes_equal, export_lerobot, import_lerobot


def _size_mb(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6


def _psnr(originals, back) -> float:
    se = sum(float(np.sum((a.frames.astype(np.float64) - b.frames) ** 2))
             for a, b in zip(originals, back, strict=True))
    n = sum(a.frames.size for a in originals)
    return float("inf") if se == 0 else float(10 * np.log10(255.0**2 / (se / n)))


def _json_psnr(value: float) -> float | None:
    return None if value == float("inf") else value  # JSON has no infinity: null = identical


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="robotap-bench dataset", description=__doc__)
    p.add_argument("--demos", type=Path, default=Path("demos/pick_place"))
    p.add_argument("--codecs", default="png,h264-lossless,av1,h264")
    args = p.parse_args(argv)
    paths = list_demos(args.demos)
    if not paths:
        p.error(f"{args.demos}: no demos (record them with robotap-record)")
    originals = [read_demo(q) for q in paths]
    h, w = originals[0].frames.shape[1:3]
    rows = {}
    with tempfile.TemporaryDirectory(prefix="robotap-dataset-") as tmp:
        for codec in args.codecs.split(","):
            out = Path(tmp) / codec
            t0 = time.perf_counter()
            export_lerobot(originals, out, video=None if codec == "png" else codec)
            t1 = time.perf_counter()
            back = import_lerobot(out)
            t2 = time.perf_counter()
            rows[codec] = {"size_mb": round(_size_mb(out), 1), "export_s": round(t1 - t0, 1),
                           "import_s": round(t2 - t1, 1),
                           "exact": all(demo_bytes_equal(a, b)
                                        for a, b in zip(originals, back, strict=True)),
                           "psnr_db": _json_psnr(round(_psnr(originals, back), 1))}
            shutil.rmtree(out)
    frames = sum(len(d) for d in originals)
    print(f"{len(originals)} demos, {frames} frames at {w}x{h} from {args.demos}")
    print(f"{'frames as':<15}{'MB':>8}{'export s':>10}{'import s':>10}{'exact':>7}{'PSNR dB':>9}")
    for codec, r in rows.items():
        print(f"{codec:<15}{r['size_mb']:>8}{r['export_s']:>10}{r['import_s']:>10}"
              f"{'yes' if r['exact'] else 'no':>7}{r['psnr_db'] if r['psnr_db'] is not None else 'inf':>9}")
    print(json.dumps({"bench": "dataset", "demos": len(originals), "frames": frames,
                      "width": int(w), "height": int(h), "codecs": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
