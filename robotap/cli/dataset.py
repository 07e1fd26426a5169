"""`robotap-dataset export DEMOS OUT` / `robotap-dataset import DATASET DEMOS`: robotap demos
as a LeRobotDataset v3.0 and back (robotap/lerobot_dataset.py). Exit 0 done, 2 bad input."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from robotap.tracking.video_codec import CODECS


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="robotap-dataset", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser("export", help="demo folder -> LeRobotDataset v3.0 folder")
    ex.add_argument("demos", type=Path)
    ex.add_argument("out", type=Path)
    ex.add_argument("--robot-type", default="robotap")
    ex.add_argument("--video", default=None, choices=sorted(CODECS), metavar="CODEC",
                    help="a video feature instead of PNG images: "
                         + "; ".join(f"{k}: {c.about}" for k, c in CODECS.items()))
    im = sub.add_parser("import", help="LeRobotDataset v3.0 folder -> demo folder")
    im.add_argument("dataset", type=Path)
    im.add_argument("demos", type=Path)
    im.add_argument("--image-key", default=None, help="the wrist camera's image feature")
    im.add_argument("--gripper", default=None, metavar="KEY[:INDEX]",
                    help="feature holding the gripper opening 0..1 (datasets robotap did not write)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from robotap.demo_format import DemoFormatError, list_demos, read_demo, write_demo
    from robotap.lerobot_dataset import DatasetError, export_lerobot, import_lerobot

    try:
        if args.cmd == "export":
            paths = list_demos(args.demos)
            if not paths:
                raise DatasetError(f"{args.demos}: no demo files (*.npz)")
            out = export_lerobot([read_demo(p) for p in paths], args.out, args.robot_type,
                                 video=args.video)
            frames = f"{args.video} video" if args.video else "PNG images"
            print(f"wrote {len(paths)} episodes to {out} (LeRobotDataset v3.0, {frames})")
        else:
            demos = import_lerobot(args.dataset, args.image_key, args.gripper)
            args.demos.mkdir(parents=True, exist_ok=True)
            for i, demo in enumerate(demos):
                write_demo(args.demos / f"{demo.metadata.task}_{i:04d}.npz", demo)
            print(f"wrote {len(demos)} demos to {args.demos}")
    except (DatasetError, DemoFormatError) as exc:
        print(f"robotap-dataset: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
