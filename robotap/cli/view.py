"""`robotap-view PATH [--demos DIR] [--bind IP] [--port N]`: watch a run, a demo or a plan in
the browser (Rerun's web viewer on 127.0.0.1, robotap/web_viewer.py). PATH: an `.rrd` (a run's
recording), a demo `.npz` or a folder of them, or a `.plan` (with `--demos`: each stage's
active points on its goal frames). Prints the URL and serves until Ctrl-C."""

from __future__ import annotations

import argparse
import signal
import sys
import tempfile
import time
from pathlib import Path


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="robotap-view", description=__doc__.splitlines()[0])
    p.add_argument("path", type=Path)
    p.add_argument("--demos", type=Path, default=None, help="the plan's demos (for a .plan)")
    p.add_argument("--bind", default="127.0.0.1",
                   help="address to serve on (loopback unless --allow-remote)")
    p.add_argument("--allow-remote", action="store_true",
                   help="serve on a non-loopback address (anyone who reaches it sees the camera)")
    p.add_argument("--port", type=int, default=0, help="web viewer port (0: a free one)")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long")
    return p.parse_args(argv)


def recordings(path: Path, demos_dir: Path | None, tmp: Path) -> list[Path]:
    """The .rrd files that show `path`."""
    from robotap.demo_format import list_demos, read_demo

    if path.suffix == ".rrd":
        return [path]
    if path.suffix == ".plan":
        from robotap.motion_plan import load_plan
        from robotap.view_recordings import plan_to_rrd

        plan = load_plan(path)
        demos = {p.stem: read_demo(p) for p in list_demos(demos_dir)} if demos_dir else {}
        if not demos:
            raise ValueError(f"{path}: a plan's goal frames are the demos' (--demos DIR)")
        return [plan_to_rrd(plan, demos, tmp / "plan.rrd")]
    from robotap.view_recordings import demo_to_rrd

    paths = list_demos(path) if path.is_dir() else [path]
    if not paths:
        raise ValueError(f"{path}: no .rrd, .plan or demo .npz")
    return [demo_to_rrd(read_demo(p), tmp / f"{p.stem}.rrd", p.stem) for p in paths]


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from robotap.demo_format import DemoFormatError
    from robotap.monitor_config import check_bind_ip
    from robotap.motion_plan import PlanFileError
    from robotap.web_viewer import serve_web

    try:
        check_bind_ip(args.bind, args.allow_remote)
    except ValueError as exc:
        print(f"robotap-view: --bind: {exc}", file=sys.stderr)
        return 2
    if not args.path.exists():
        print(f"robotap-view: {args.path}: no such file or folder", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="robotap-view-") as tmp:
        try:
            files = recordings(args.path, args.demos, Path(tmp))
        except (ValueError, DemoFormatError, PlanFileError) as exc:
            print(f"robotap-view: {exc}", file=sys.stderr)
            return 2
        # SIGTERM (a service manager, a test) ends the wait like Ctrl-C, so that the server's
        # process group is stopped too.
        signal.signal(signal.SIGTERM, _interrupt)
        viewer = serve_web(args.bind, args.port, files=files)
        print(f"robotap-view: open {viewer.url}", flush=True)
        try:
            deadline = None if args.seconds is None else time.monotonic() + args.seconds
            while viewer.process.poll() is None and (deadline is None or time.monotonic() < deadline):
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
        finally:
            viewer.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
