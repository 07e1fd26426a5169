"""The README's results table, regenerated from the code as it is: every row is a full
`robotap-runtime --config configs/sim_<task>.toml` run (demos, plan, episodes) in its own
process, read back from the run's `summary.json` (robotap/sim/evaluation/episodes.py).

    robotap-bench results --tasks pick_place --latencies 0,0.1,0.3 --episodes 20 --first-seed 2000
    robotap-bench results --tasks pick_place,stack,insert,press_slide --episodes 20 \
        --first-seed 2000 --out docs/results.md

`--busy N` runs N busy-loop processes alongside every row (capture-to-command latency under
load: `--busy 2` keeps both cores of this project's machine busy; the outcomes stay the same).

Each (task, latency) pair is one row; `--set key=value` goes to every run. Runs go to
`<runs-dir>/<task>_lat<latency>/`. Prints the table (Markdown: success, the task's score
medians, the plan's digest, each failure's seed and reason), the commit, the date and the
machine's load before and after, then one JSON line with `"bench": "results"`. Rerun on the
same commit, it prints the same table: the outcomes do not depend on the wall clock
(tests/e2e/test_reproducibility.py); only the latency column does.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TASKS = ("pick_place", "stack", "insert", "press_slide")


def parse_args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="robotap-bench results", description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", default="pick_place",
                    help=f"comma-separated, of {', '.join(TASKS)} (default pick_place)")
    ap.add_argument("--latencies", default="",
                    help="comma-separated sim.perception_latency_s values (default: the config's)")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=2000,
                    help="first evaluation seed (2000-2999: held out from tuning; default 2000)")
    ap.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE")
    ap.add_argument("--runs-dir", default="runs/results")
    ap.add_argument("--busy", type=int, default=0, metavar="N",
                    help="run N busy-loop processes alongside every row (default 0)")
    ap.add_argument("--out", default="", help="also write the Markdown table to this file")
    ap.add_argument("--render", nargs="+", default=None, metavar="SUMMARY_JSON",
                    help="only print the table of finished runs' summary.json files")
    args = ap.parse_args(argv)
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    bad = [t for t in tasks if t not in TASKS]
    if bad or not tasks:
        ap.error(f"--tasks: unknown task(s) {bad}; choose from {', '.join(TASKS)}")
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    if not 0 <= args.busy <= 64:
        ap.error("--busy must be 0-64 processes")
    try:
        args.latency_list = [float(x) if x.strip() != "measured" else "measured"
                             for x in args.latencies.split(",") if x.strip()] or [None]
    except ValueError:
        ap.error(f"--latencies: {args.latencies!r} is not a list of seconds or 'measured'")
    args.task_list = tasks
    return args


def run_row(task: str, latency: float | str | None, args: argparse.Namespace) -> dict:
    label = "config" if latency is None else f"{latency}"
    # Absolute: the runtime runs in the checkout (its demos/, plans/), which need not be
    # where this was started from; the summary is read back from here.
    runs_dir = Path(args.runs_dir).resolve() / f"{task}_lat{label}"
    cmd = [sys.executable, "-m", "robotap.cli.runtime", "--config",
           str(REPO / "configs" / f"sim_{task}.toml"),
           "--set", f"episodes.count={args.episodes}",
           "--set", f"episodes.first_seed={args.first_seed}",
           "--set", f"runtime.runs_dir={json.dumps(str(runs_dir))}"]
    if latency is not None:
        value = json.dumps(latency) if isinstance(latency, str) else repr(latency)
        cmd += ["--set", f"sim.perception_latency_s={value}"]
    for item in args.overrides:
        cmd += ["--set", item]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    started = time.monotonic()
    print(f"running {task} (latency {label}): {' '.join(cmd[3:])}", flush=True)
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(args.busy)]
    try:
        proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
    wall = time.monotonic() - started
    summary_file = runs_dir / f"sim_{task}" / "summary.json"
    if proc.returncode != 0 or not summary_file.exists():
        tail = (proc.stdout + proc.stderr)[-2000:]
        return {"task": task, "latency": label, "error": f"exit {proc.returncode}: {tail}",
                "wall_s": round(wall, 1)}
    summary = json.loads(summary_file.read_text())
    summary["wall_s"] = round(wall, 1)
    summary["latency"] = label
    return summary


def _fmt_scores(medians: dict) -> str:
    return ", ".join(f"{k} {v:g}" for k, v in sorted(medians.items())) or "-"


def _failure(o: dict) -> str:
    """Why an episode failed, in a table cell: the plan's reason, or (the plan ran to its end
    but the task was not done) the scores."""
    if o["plan_outcome"] == "succeeded":
        scores = ", ".join(f"{k} {'n/a' if v is None else f'{v:.1f}'}"  # JSON null: inf
                           for k, v in sorted(o["score"].items()))
        return f"{o['seed']}: plan ran to its end, task not done ({scores})"
    # "duration N s reached" is the supervisor's reason for the time limit; any other reason
    # of a run left running (a protective stop) is why it stopped.
    if o["plan_outcome"] == "running" and (not o["reason"] or o["reason"].startswith("duration")):
        return f"{o['seed']}: plan still running at the time limit"
    return f"{o['seed']}: {o['reason']}"[:170]


def _task(row: dict) -> str:
    """The task, and the robot where it is not the gantry (summaries before `sim.robot`
    existed have no robot: the gantry)."""
    robot = row.get("robot", "gantry")
    return row["task"] if robot == "gantry" else f"{row['task']} ({robot})"


def table(rows: list[dict]) -> str:
    lines = ["| task | tracker | latency (s) | seeds | success | score medians | plan digest "
             "| failures (seed: reason) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['task']} | | {r['latency']} | | run failed | | | "
                         f"{r['error'].splitlines()[-1] if r['error'] else ''} |")
            continue
        outcomes = r["outcomes"]
        seeds = f"{outcomes[0]['seed']}-{outcomes[-1]['seed']}" if outcomes else "-"
        fails = "; ".join(_failure(o) for o in outcomes if not o["success"]) or "-"
        lines.append(
            f"| {_task(r)} | {r['tracker']} | {r['perception_latency_s']} | {seeds} | "
            f"{r['successes']}/{r['episodes']} ({100 * r['success_rate']:.0f}%) | "
            f"{_fmt_scores(r['score_medians'])} | {r['plan_digest'][:12]} | {fails} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    if args.render:
        rows = [json.loads(Path(f).read_text()) for f in args.render]
        print(table(rows))
        return 0
    load_before = os.getloadavg()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO,
                            capture_output=True, text=True).stdout.strip() or "unknown"
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                cwd=REPO, capture_output=True, text=True).stdout.strip())
    rows = [run_row(task, lat, args) for task in args.task_list for lat in args.latency_list]
    load_after = os.getloadavg()
    text = table(rows)
    date = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    header = (f"commit {commit}{' (with uncommitted changes)' if dirty else ''}, {date}, "
              f"{os.cpu_count()} CPUs, load average {load_before[0]:.1f} before, "
              f"{load_after[0]:.1f} after; {args.episodes} episodes from seed {args.first_seed}"
              + (f"; {args.busy} busy-loop processes alongside" if args.busy else ""))
    print()
    print(header)
    print(text)
    for r in rows:
        if "error" not in r:
            print(f"{r['task']} latency {r['latency']}: capture->command p50 "
                  f"{r.get('latency_ms_p50')} ms, p99 {r['latency_ms_p99']} ms, "
                  f"{r['wall_s']} s wall")
    if args.out:
        Path(args.out).write_text(f"{header}\n\n{text}\n")
    print(json.dumps({
        "bench": "results", "commit": commit, "dirty": dirty, "episodes": args.episodes,
        "first_seed": args.first_seed, "busy": args.busy,
        "rows": [{k: r.get(k) for k in ("task", "robot", "tracker", "latency",
                                          "perception_latency_s",
                                          "successes", "episodes", "success_rate",
                                          "score_medians", "plan_digest", "latency_ms_p50",
                                          "latency_ms_p99",
                                          "wall_s", "error")} for r in rows],
    }))
    return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
