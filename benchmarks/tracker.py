"""TAPIR online tracker speed: causal step at 8 and 128 queries, query init, compile, bf16;
side by side with the official code; fps and memory per query count and frame size.

Weights: an official checkpoint if `--checkpoint` is given, otherwise the deterministic SPEC §16
recipe written as an official-format `.npy` (speed does not depend on the values). Frames: the
reference fixture video (256x256, 6 frames) when `../shared/specs/tapir` is there, else a
synthetic moving texture. Times are wall-clock per call after warm-up (median and min of
`--steps` calls); this CPU is shared, so figures are noisy.

    robotap-bench tracker [--variant causal_tapir] [--checkpoint FILE] [--steps 10] [--no-bf16]
    robotap-bench tracker --reference-tapnet DIR --reference-python VENV/bin/python [--rounds 2]
    robotap-bench tracker --device gpu    # fps at 8/128/512 queries, 256x256 and 480x480 frames

Side by side (`--reference-tapnet`): the official haiku model from a local copy of
google-deepmind/tapnet, in its own virtual environment (`benchmarks/_tapnet_worker.py`; the
official code is read from DIR at run time, never copied into this repository), built and
jitted as its causal live demo does, on the same weights, frames and queries. Blocks of
`--steps` steps alternate, ours then the official, `--rounds` times, so both see the same load;
the speed-up is the median of the rounds' ratios. The official model's tracks on the same 128
queries are compared with ours (`reference_max_dev_px`).

The sweep (`--sweep`, implied by `--device gpu`): every `--queries` x `--sizes` pair, the
model run at that size (`TapirTrackerConfig.resolution`: above 256x256 it also refines at the
larger resolutions, as the official model does on larger frames; 480x480: two), on the
fixture's frames resized to it; fps from the median step, and the device's peak memory on an
accelerator (the process's peak RSS on a CPU).

`--profile`: the online step's stages, each jitted alone, against XLA's FLOP count and this
device's float32 matmul rate (what the stages could reach).

The official code's figures come only from `--reference-tapnet` (the same run, the same load):
a figure from another day or another machine is no comparison. docs/tapir_speed.md has the
measured ones and the profile.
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

from robotap.cli.launch import ALLOCATOR_TUNABLES, allocator_in_effect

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


def parse_ints(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: comma-separated whole numbers expected") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: at least one number, each >= 1")
    return values


def select_device(device: str | None) -> None:
    """Keep JAX on the CPU for `device` "cpu" (before it picks a backend). "gpu" is JAX's own
    default wherever its CUDA wheels find a GPU, checked after import (`main`)."""
    if device != "cpu":
        return
    if "jax" in sys.modules:
        sys.modules["jax"].config.update("jax_platforms", "cpu")
    else:
        os.environ["JAX_PLATFORMS"] = "cpu"


def device_memory_mb(jax) -> float | None:
    """Peak bytes the default device has held (accelerators; None on a CPU, where the peak
    RSS stands for it)."""
    stats = jax.devices()[0].memory_stats() if jax.default_backend() != "cpu" else None
    if not stats:
        return None
    return stats.get("peak_bytes_in_use", stats.get("bytes_in_use", 0)) / 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="robotap-bench tracker", description=__doc__.split("\n")[0])
    ap.add_argument("--variant", default="causal_tapir", choices=sorted(FILES))
    ap.add_argument("--checkpoint", type=Path, help="official checkpoint (default: recipe weights)")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--no-bf16", action="store_true", help="skip the bfloat16 measurement")
    ap.add_argument("--device", choices=("cpu", "gpu"),
                    help="run on this device (default: JAX's default); gpu needs the `cuda` extra")
    ap.add_argument("--sweep", action="store_true",
                    help="also time every --queries x --sizes pair (fps and memory); implied by --device gpu")
    ap.add_argument("--queries", type=parse_ints, default=None,
                    help="query counts of the sweep (default 8,128; 8,128,512 with --device gpu)")
    ap.add_argument("--sizes", type=parse_ints, default=(256, 480),
                    help="square camera frame sizes of the sweep, px (default 256,480)")
    ap.add_argument("--reference-tapnet", type=Path, metavar="DIR",
                    help="a folder holding the official `tapnet` package (e.g. `git archive` of "
                         "google-deepmind/tapnet): time its online step side by side with ours")
    ap.add_argument("--reference-python", type=Path, metavar="PY",
                    help="the interpreter of a virtual environment with the official code's "
                         "dependencies (jax, dm-haiku, chex, einshape, einops, optax, jaxtyping)")
    ap.add_argument("--profile", action="store_true",
                    help="time the online step's stages one by one against XLA's FLOP count")
    ap.add_argument("--reference-size", type=int, default=256, metavar="S",
                    help="side by side on SxS frames (default 256; above it both models refine "
                         "at more resolutions, ours with [tracker.tapir] resolution = [S, S])")
    ap.add_argument("--reference-allocator", choices=("system", "robotap"), default="system",
                    help="the official code's memory allocator: as the system sets it (default, "
                         "as it ships) or with robotap's settings (robotap.cli.launch)")
    ap.add_argument("--rounds", type=int, default=2,
                    help="side-by-side rounds: ours then the reference, --steps steps each (default 2)")
    args = ap.parse_args(argv)
    if (args.reference_tapnet is None) != (args.reference_python is None):
        ap.error("--reference-tapnet and --reference-python go together")
    if args.reference_tapnet is not None:
        if not (args.reference_tapnet / "tapnet" / "models" / "tapir_model.py").is_file():
            ap.error(f"--reference-tapnet {args.reference_tapnet}: no tapnet/models/tapir_model.py in it")
        if not args.reference_python.is_file():
            ap.error(f"--reference-python {args.reference_python}: no such interpreter")
    if args.reference_size < 256 or args.reference_size % 8:
        ap.error(f"--reference-size {args.reference_size}: a multiple of 8, at least 256")
    if args.steps < 1 or args.rounds < 1:
        ap.error("--steps and --rounds must be >= 1")

    select_device(args.device)
    import jax

    if args.device == "gpu" and jax.default_backend() != "gpu":
        print(f"robotap-bench tracker: --device gpu, but JAX sees only {jax.default_backend()!r} "
              "(on a machine with an NVIDIA GPU: python3 tasks.py setup --extras cuda)", file=sys.stderr)
        return 2
    queries_swept = args.queries or ((8, 128, 512) if args.device == "gpu" else (8, 128))
    sweep = args.sweep or args.device == "gpu"

    from robotap.algorithms.tapir import fixture_weights, parameters
    from robotap.algorithms.tapir.config import RELEASED_CHECKPOINTS
    from robotap.tracking import tapir_checkpoint as checkpoint
    from robotap.tracking.tapir_backend import TapirTracker, TapirTrackerConfig

    tmp = tempfile.TemporaryDirectory()
    path = args.checkpoint
    if path is None:
        path = Path(tmp.name) / FILES[args.variant]
        shapes = parameters.parameter_shapes(RELEASED_CHECKPOINTS[path.name])
        checkpoint.save_checkpoint(path, fixture_weights.recipe_params(shapes))
    specs = specs_dir()
    fixture = dict(np.load(specs / f"fixture_{args.variant}.npz")) if specs else None
    video = fixture["video"] if fixture else synthetic_video()
    base_q = fixture["query_points"] if fixture else np.array([[0, 64.0, 64.0], [0, 128.5, 190.25]], np.float32)

    def queries(n: int, size: int = 256) -> np.ndarray:
        """n query points (t = 0, y, x) of a size x size frame, the same ones for every run."""
        rng = np.random.default_rng(1)
        q = np.concatenate([base_q] * (n // len(base_q) + 1))[:n].copy()
        q[len(base_q) :, 1:] = np.clip(q[len(base_q) :, 1:] + rng.uniform(-20, 20, (n - len(base_q), 2)), 1, 255)
        q[:, 0] = 0
        q[:, 1:] *= size / 256.0
        return q.astype(np.float32)

    rows: list[tuple[str, str]] = []
    result: dict[str, object] = {"bench": "tracker", "variant": args.variant}
    t0 = time.perf_counter()
    tracker = TapirTracker.from_checkpoint(path, variant=args.variant)
    rows.append(("load checkpoint", f"{time.perf_counter() - t0:.2f} s"))
    buckets = tuple(sorted({8, 128, *(queries_swept if sweep else ())}))
    cfg = TapirTrackerConfig(buckets=buckets)

    def start(tr, n: int, frames: np.ndarray) -> float:
        """Queries from frame 0, then the first step (the compile); returns its seconds."""
        tr.set_queries(tr.query_features(frames[:1], queries(n, frames.shape[1])))
        t0 = time.perf_counter()
        tr.step(frames[0])
        return time.perf_counter() - t0

    def stepper(tr, frames: np.ndarray):
        i = [0]

        def step():
            i[0] += 1
            tr.step(frames[i[0] % len(frames)])
        return step

    def online(tr, n: int, key: str) -> None:
        compile_s = start(tr, n, video)
        faults0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        med, mn, cpu = timed(stepper(tr, video), args.steps)
        # Minor page faults a step: memory the allocator handed back and maps in again.
        faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults0) / args.steps
        label = f"online step, {n} queries" + (" (bf16 mixer)" if key else "")
        rows.append((label, f"median {med:.3f} s, min {mn:.3f} s, cpu {cpu:.3f} s, first call "
                            f"{compile_s:.2f} s, {faults:.0f} page faults a step"))
        result[f"{key}online_s_{n}"] = round(med, 4)
        result[f"{key}page_faults_{n}"] = round(faults)
        if n == 128 and not key:
            result["compile_s"] = round(compile_s, 2)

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

    if args.profile:
        matmul_peak(args.steps, rows, result)
        for n in (8, 128):
            profile_stages(tracker, n, video, queries, args.steps, rows, result)

    if args.reference_tapnet is not None:
        size = args.reference_size
        ours = tracker if size == 256 else TapirTracker(tracker.checkpoint, TapirTrackerConfig(
            buckets=(8, 128), resolution=(size, size)))
        clip = video if size == 256 else np.stack([cv2_resize(f, size) for f in video])
        side_by_side(args, path, Path(tmp.name), clip, lambda n: queries(n, size), ours, stepper,
                     start, rows, result)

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
    rows.append(("causal state, 128 queries (measured)", f"{state_mb:.0f} MB"))
    result["state_mb_128"] = round(state_mb, 1)

    if sweep:
        from robotap.algorithms.tapir.model import online_sizes

        for size in args.sizes:
            # The model at the camera's size: above 256x256 it refines at every resolution
            # up to it (SPEC §11, `TapirTrackerConfig.resolution`), as the official model
            # does on such frames. Frames: the fixture's, resized to that size.
            at = TapirTracker(tracker.checkpoint, TapirTrackerConfig(
                buckets=tuple(sorted(set(queries_swept))), resolution=(size, size)))
            frames = np.stack([cv2_resize(f, size) for f in video])
            levels = len(online_sizes(size, size)) - 1 if size != 256 else 1
            for n in queries_swept:
                compile_s = start(at, n, frames)
                med, mn, _ = timed(stepper(at, frames), args.steps)
                mem = device_memory_mb(jax)
                rows.append((f"model at {size}x{size} ({levels} refinement resolution"
                             f"{'s' if levels > 1 else ''}), {n} queries",
                             f"{1 / med:.1f} fps (median {med * 1e3:.1f} ms, min {mn * 1e3:.1f} ms), "
                             f"first call {compile_s:.2f} s"
                             + (f", device memory peak {mem:.0f} MB" if mem is not None else "")))
                result[f"fps_{size}_{n}"] = round(1 / med, 2)
        mem = device_memory_mb(jax)
        if mem is not None:
            result["device_peak_mb"] = round(mem, 1)

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rows.append(("peak RSS of this process", f"{peak:.0f} MB"))
    rows.append(("load average (1 min; other work on this CPU)", f"{os.getloadavg()[0]:.2f}"))
    allocator = "robotap" if allocator_in_effect(os.environ) else "system"
    rows.append(("memory allocator (robotap.cli.launch)", allocator))
    result["allocator"] = allocator
    device = jax.devices()[0]
    rows.append(("device", f"{device.device_kind} ({jax.default_backend()}), {os.cpu_count()} cpus"))
    result["peak_rss_mb"] = round(peak, 1)
    result["device"] = f"{device.device_kind} ({jax.default_backend()})"
    width = max(len(r[0]) for r in rows)
    print(f"TAPIR tracker ({args.variant}, {'checkpoint ' + str(args.checkpoint) if args.checkpoint else 'recipe weights'})")
    for name, value in rows:
        print(f"  {name:<{width}}  {value}")
    tmp.cleanup()
    print(json.dumps(result))
    return 0


def compiled_flops(fn, *args) -> float:
    """XLA's FLOP count of one call of `fn` (jitted) on `args`."""
    cost = fn.lower(*args).compile().cost_analysis()
    if isinstance(cost, list):  # older JAX: one dict per program
        cost = cost[0] if cost else {}
    return float((cost or {}).get("flops", float("nan")))


def profile_stages(tracker, n: int, video: np.ndarray, queries, steps: int, rows: list,
                   result: dict) -> None:
    """The online step of `n` points, stage by stage, each jitted alone: median wall time,
    XLA's FLOP count, and the rate. The stages' sum exceeds the whole step a little (each
    stage's inputs cross a program boundary)."""
    import jax
    import jax.numpy as jnp

    from robotap.algorithms.tapir.backbone import feature_grid
    from robotap.algorithms.tapir.cost_volume import initial_estimate
    from robotap.algorithms.tapir.layers import preprocess_frames
    from robotap.algorithms.tapir.refinement import (
        Iterate,
        _static_features,
        mixer_input,
        pips_correlations,
        pips_mixer_step,
        refine_step,
    )
    from robotap.tracking.tapir_backend import _step

    tracker.set_queries(tracker.query_features(video[:1], queries(n)))
    params, config = tracker._params, tracker._model_config
    query, state = tracker._query, tracker._state
    frame = jnp.asarray(video[1])

    grid_fn = jax.jit(lambda p, f: feature_grid(p, preprocess_frames(f[None])))
    grid = grid_fn(params, frame)
    init_fn = jax.jit(lambda h, q, g: initial_estimate(h, q, g, config.softmax_temperature))
    init = init_fn(params["heads"], query.lowres, grid.lowres)
    first = Iterate(init.positions, init.occlusion, init.expected_dist)
    refine_fn = jax.jit(lambda p, g, q, i, s: refine_step(p, config, g, q, i, s).iterates[-1])
    feat = _static_features(query, 1)
    corr_fn = jax.jit(lambda g, i, f: mixer_input(
        i.occlusion, i.expected_dist, f, pips_correlations(g, f, i.positions, config.pyramid_level)))
    x = corr_fn(grid, first, feat)
    past = tuple(tuple(a[0] for a in part) for part in state)  # iteration 0's context
    mixer_fn = jax.jit(lambda m, x, past: pips_mixer_step(m, x, past)[0])
    step_fn = jax.jit(lambda p, f, q, s: _step(p, config, f, q, s)[0])

    # XLA counts a loop's body once, so the refinement's FLOPs are its iterations' sum and the
    # whole step's the sum of its stages'; the others are XLA's own count of their program.
    iters = config.num_pips_iter
    stages = [
        ("backbone (ResNet, feature grids)", grid_fn, (params, frame)),
        ("initial estimate (cost volume)", init_fn, (params["heads"], query.lowres, grid.lowres)),
        ("one iteration: correlations", corr_fn, (grid, first, feat)),
        ("one iteration: mixer (12 blocks)", mixer_fn, (params["mixer"], x, past)),
        (f"refinement, {iters} iterations", refine_fn, (params, grid, query, first, state)),
        ("whole step (one program)", step_fn, (params, frame, query, state)),
    ]
    flops_of: list[float] = []
    for label, fn, args in stages:
        if label.startswith("refinement"):
            flops = iters * (flops_of[2] + flops_of[3])
        elif label.startswith("whole step"):
            flops = flops_of[0] + flops_of[1] + flops_of[4]
        else:
            flops = compiled_flops(fn, *args)
        flops_of.append(flops)
        jax.block_until_ready(fn(*args))  # compiled; now time it
        med, _, _ = timed(lambda fn=fn, args=args: jax.block_until_ready(fn(*args)), steps)
        rate = flops / med / 1e9 if med > 0 else float("nan")
        rows.append((f"profile {n} q: {label}",
                     f"{med * 1e3:7.1f} ms  {flops / 1e9:6.2f} GFLOP  {rate:5.1f} GFLOP/s"))
        key = label.split(" (")[0].split(",")[0].replace(":", "").replace(" ", "_")
        result[f"profile_{n}_{key}_ms"] = round(med * 1e3, 2)
        result[f"profile_{n}_{key}_gflop"] = round(flops / 1e9, 3)


def matmul_peak(steps: int, rows: list, result: dict) -> None:
    """What this device's float32 matrix product reaches (1024^3, jitted): the yardstick of
    the profile's rates."""
    import jax
    import jax.numpy as jnp

    a = jnp.asarray(np.random.default_rng(0).standard_normal((1024, 1024), np.float32))
    f = jax.jit(lambda a: a @ a)
    jax.block_until_ready(f(a))
    med, mn, _ = timed(lambda: jax.block_until_ready(f(a)), max(steps, 5))
    rows.append(("float32 matmul 1024^3 (this device's rate)",
                 f"{2 * 1024**3 / med / 1e9:.1f} GFLOP/s median, {2 * 1024**3 / mn / 1e9:.1f} best"))
    result["matmul_gflops"] = round(2 * 1024**3 / med / 1e9, 1)


def cv2_resize(frame: np.ndarray, size: int) -> np.ndarray:
    import cv2

    if frame.shape[:2] == (size, size):
        return frame
    return cv2.resize(frame, (size, size), interpolation=cv2.INTER_LINEAR)


# The official model's keyword arguments per variant, as its causal demos pass them (SPEC §1).
REFERENCE_KWARGS = {
    "causal_tapir": {"use_causal_conv": True, "bilinear_interp_with_depthwise_conv": False},
    "causal_bootstapir": {"use_causal_conv": True, "bilinear_interp_with_depthwise_conv": False,
                          "pyramid_level": 1, "extra_convs": True, "softmax_temperature": 10.0},
}


class ReferenceProcess:
    """The official code in its own interpreter (`benchmarks/_tapnet_worker.py`), one JSON
    line per request and answer."""

    def __init__(self, python: Path, tapnet_dir: Path, allocator: str = "system") -> None:
        import subprocess

        worker = Path(__file__).resolve().parent / "_tapnet_worker.py"
        # Its own environment: nothing of this process's JAX settings or path leaks into it.
        # (JAX_PLATFORMS, set by --device, is kept: both run on the same device).
        # Its allocator is the system's unless asked for ours (robotap.cli.launch), so that
        # the comparison says which settings each side ran with.
        env = {k: v for k, v in os.environ.items()
               if not k.startswith(("PYTHON", "VIRTUAL_ENV")) and k != "GLIBC_TUNABLES"}
        if allocator == "robotap":
            env["GLIBC_TUNABLES"] = ":".join(ALLOCATOR_TUNABLES)
        self.proc = subprocess.Popen([str(python), str(worker), str(tapnet_dir.resolve())],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     env=env, cwd=tempfile.gettempdir())

    def ask(self, **request) -> dict:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps(request) + "\n")
        self.proc.stdin.flush()
        while True:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError(f"the reference process ended (exit {self.proc.wait()}) "
                                   f"answering {request.get('cmd')!r}; its error is above")
            try:
                answer = json.loads(line)
            except json.JSONDecodeError:
                continue  # something the official code printed
            if not isinstance(answer, dict) or "ok" not in answer:
                continue
            if not answer["ok"]:
                raise RuntimeError(f"reference {request.get('cmd')!r}: {answer.get('error')}")
            return answer

    def close(self) -> None:
        try:
            self.ask(cmd="quit")
        except (RuntimeError, OSError):
            pass
        self.proc.wait(timeout=30)


def side_by_side(args, checkpoint_path: Path, scratch: Path, video: np.ndarray, queries, tracker,
                 stepper, start, rows: list, result: dict) -> None:
    """Ours and the official online step on the same weights, frames and queries, timed in
    alternating blocks (ours, reference, ours, reference, ...) so both see the same load.
    video: [T, S, S, 3]; queries(n): n (t, y, x) points of those frames."""
    size = video.shape[1]
    result["reference_size"] = size
    video_npz = scratch / "reference_video.npz"
    np.savez(video_npz, video=video)
    ref = ReferenceProcess(args.reference_python, args.reference_tapnet, args.reference_allocator)
    result["reference_allocator"] = args.reference_allocator
    try:
        ref.ask(cmd="load", checkpoint=str(checkpoint_path), video=str(video_npz),
                kwargs=REFERENCE_KWARGS[args.variant])
        for n in (8, 128):
            start(tracker, n, video)
            ref_first = ref.ask(cmd="queries", points=queries(n).tolist())["first_call_s"]
            ours_t, ref_t, ratios = [], [], []
            step = stepper(tracker, video)
            for _ in range(args.rounds):
                med, _, _ = timed(step, args.steps)
                ref_med = float(np.median(ref.ask(cmd="time", steps=args.steps)["seconds"]))
                ours_t.append(med)
                ref_t.append(ref_med)
                ratios.append(ref_med / med)
            result[f"reference_online_s_{n}"] = round(float(np.median(ref_t)), 4)
            result[f"side_by_side_online_s_{n}"] = round(float(np.median(ours_t)), 4)
            result[f"speedup_{n}"] = round(float(np.median(ratios)), 2)
            rows.append((f"side by side, {size}x{size}, {n} queries: official / ours",
                         " | ".join(f"{r:.3f} / {o:.3f} s" for r, o in zip(ref_t, ours_t, strict=True))
                         + f" -> {np.median(ratios):.2f}x (median of {args.rounds} rounds; "
                         f"official first call {ref_first:.1f} s)"))
        # The same 128 queries through the 6 frames from a fresh state, both models.
        ref.ask(cmd="queries", points=queries(128).tolist())
        theirs = np.asarray(ref.ask(cmd="tracks")["tracks"], np.float32)
        tracker.set_queries(tracker.query_features(video[:1], queries(128)))
        mine = np.stack([tracker.step(f)[0] for f in video], axis=1)
        dev = float(np.abs(mine - theirs).max())
        rows.append((f"max |ours - official| tracks, {size}x{size}, 128 q x {len(video)} frames",
                     f"{dev:.2e} px"))
        result["reference_max_dev_px"] = dev
    finally:
        ref.close()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
