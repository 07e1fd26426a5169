"""TAPIR online tracker speed: causal step at 8 and 128 queries, query init, compile, bf16.

Weights: an official checkpoint if `--checkpoint` is given, otherwise the deterministic SPEC §16
recipe written as an official-format `.npy` (speed does not depend on the values). Frames: the
reference fixture video (256x256, 6 frames) when `../shared/specs/tapir` is there, else a
synthetic moving texture. Times are wall-clock per call after warm-up (median and min of
`--steps` calls); this CPU is shared, so figures are noisy.

    robotap-bench tracker [--variant causal_tapir] [--checkpoint FILE] [--steps 10] [--no-bf16]

Reference (official haiku code, SPEC §20, same 2-core CPU): causal TAPIR 0.42 s at 8 queries,
2.86 s at 128; query init 0.16 / 0.21 s; causal BootsTAPIR 1.43 / 4.28 s.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
FILES = {"causal_tapir": "causal_tapir_checkpoint.npy", "causal_bootstapir": "causal_bootstapir_checkpoint.npy"}


def specs_dir() -> Path | None:
    env = os.environ.get("ROBOTAP_SPECS")
    for c in ([Path(env), Path(env) / "tapir"] if env else []) + [REPO.parent / "shared" / "specs" / "tapir"]:
        if (c / "fixture_causal_tapir.npz").is_file():
            return c
    return None


def synthetic_video(frames: int = 6) -> np.ndarray:
    rng = np.random.default_rng(0)
    canvas = rng.integers(0, 256, (320, 320, 3), dtype=np.uint8)
    return np.stack([canvas[3 * t : 3 * t + 256, 5 * t : 5 * t + 256] for t in range(frames)])


def timed(fn, steps: int) -> tuple[float, float, float]:
    """Median and min wall seconds, and median CPU seconds of this process, per call."""
    ts, cs = [], []
    for _ in range(steps):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    return float(np.median(ts)), float(min(ts)), float(np.median(cs))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="robotap-bench tracker", description=__doc__.split("\n")[0])
    ap.add_argument("--variant", default="causal_tapir", choices=sorted(FILES))
    ap.add_argument("--checkpoint", type=Path, help="official checkpoint (default: recipe weights)")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--no-bf16", action="store_true", help="skip the bfloat16 measurement")
    args = ap.parse_args(argv)

    import jax

    from robotap.algorithms.tapir import fixture_weights, parameters
    from robotap.algorithms.tapir.config import RELEASED_CHECKPOINTS
    from robotap.tracking import tapir_checkpoint as checkpoint
    from robotap.tracking.tapir_backend import TapirTracker, TapirTrackerConfig

    tmp = None
    path = args.checkpoint
    if path is None:
        tmp = tempfile.TemporaryDirectory()
        path = Path(tmp.name) / FILES[args.variant]
        shapes = parameters.parameter_shapes(RELEASED_CHECKPOINTS[path.name])
        checkpoint.save_checkpoint(path, fixture_weights.recipe_params(shapes))
    specs = specs_dir()
    fixture = dict(np.load(specs / f"fixture_{args.variant}.npz")) if specs else None
    video = fixture["video"] if fixture else synthetic_video()
    base_q = fixture["query_points"] if fixture else np.array([[0, 64.0, 64.0], [0, 128.5, 190.25]], np.float32)
    rng = np.random.default_rng(1)

    def queries(n: int) -> np.ndarray:
        q = np.concatenate([base_q] * (n // len(base_q) + 1))[:n].copy()
        q[len(base_q) :, 1:] = np.clip(q[len(base_q) :, 1:] + rng.uniform(-20, 20, (n - len(base_q), 2)), 1, 255)
        q[:, 0] = 0
        return q.astype(np.float32)

    rows: list[tuple[str, str]] = []
    result: dict[str, object] = {"bench": "tracker", "variant": args.variant}
    t0 = time.perf_counter()
    tracker = TapirTracker.from_checkpoint(path, variant=args.variant)
    rows.append(("load checkpoint", f"{time.perf_counter() - t0:.2f} s"))
    cfg = TapirTrackerConfig(buckets=(8, 128))

    def online(tr, n: int, key: str) -> np.ndarray:
        tr.set_queries(tr.query_features(video[:1], queries(n)))
        t0 = time.perf_counter()
        first = tr.step(video[0])[0]
        compile_s = time.perf_counter() - t0
        i = [0]

        def step():
            i[0] += 1
            tr.step(video[i[0] % len(video)])

        med, mn, cpu = timed(step, args.steps)
        label = f"online step, {n} queries" + (" (bf16 mixer)" if key else "")
        rows.append((label, f"median {med:.3f} s, min {mn:.3f} s, cpu {cpu:.3f} s, first call {compile_s:.2f} s"))
        result[f"{key}online_s_{n}"] = round(med, 4)
        if n == 128 and not key:
            result["compile_s"] = round(compile_s, 2)
        return first

    tracker = TapirTracker(tracker.checkpoint, cfg)
    for n in (8, 128):
        online(tracker, n, "")
    q128 = queries(128)
    tracker.query_features(video[:1], q128)
    med, mn, cpu = timed(lambda: tracker.query_features(video[:1], q128), args.steps)
    rows.append(("query init, 1 frame, 128 queries", f"median {med:.3f} s, min {mn:.3f} s, cpu {cpu:.3f} s"))
    result["query_init_s_128"] = round(med, 4)

    # Accuracy against the reference online loop (8 fixture queries), float32.
    if fixture is not None:
        tracker.set_queries(tracker.query_features(video, fixture["query_points"]))
        tracks = np.stack([tracker.step(f)[0] for f in video], axis=1)
        dev = float(np.abs(tracks - fixture["online_tracks"][0]).max())
        rows.append(("max |tracks - reference online| (8 q)", f"{dev:.2e} px"))
        result["fixture_max_dev_px"] = dev

    def run128(tr) -> np.ndarray:
        tr.set_queries(tr.query_features(video[:1], q128))
        return np.stack([tr.step(f)[0] for f in video], axis=1)

    if not args.no_bf16:
        bf = TapirTracker(tracker.checkpoint, TapirTrackerConfig(buckets=(8, 128), precision="bfloat16"))
        online(bf, 128, "bf16_")
        dev = np.abs(run128(bf) - run128(tracker))
        rows.append(("bf16 vs float32 tracks, 128 q x 6 frames", f"max {dev.max():.2f} px, median {np.median(dev):.3f} px"))
        result["bf16_max_dev_px"] = round(float(dev.max()), 4)
        result["bf16_median_dev_px"] = round(float(np.median(dev)), 4)
    # The causal state as the tracker holds it after 128 queries (every array of its pytree).
    tracker.set_queries(tracker.query_features(video[:1], q128))
    state_mb = sum(np.asarray(leaf).nbytes for leaf in jax.tree_util.tree_leaves(tracker._state)) / 1e6
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rows.append(("causal state, 128 queries (measured)", f"{state_mb:.0f} MB"))
    rows.append(("peak RSS of this process", f"{peak:.0f} MB"))
    rows.append(("load average (1 min; other work on this CPU)", f"{os.getloadavg()[0]:.2f}"))
    rows.append(("device", f"{jax.devices()[0].device_kind} ({jax.default_backend()}), {os.cpu_count()} cpus"))
    result["state_mb_128"] = round(state_mb, 1)
    result["peak_rss_mb"] = round(peak, 1)
    width = max(len(r[0]) for r in rows)
    print(f"TAPIR tracker ({args.variant}, {'checkpoint ' + str(args.checkpoint) if args.checkpoint else 'recipe weights'})")
    for name, value in rows:
        print(f"  {name:<{width}}  {value}")
    if tmp is not None:
        tmp.cleanup()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
