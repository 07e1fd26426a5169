"""The simulated main job: demos -> plan -> K evaluation episodes, all from one config.

`robotap-runtime --config configs/sim_pick_place.toml` with `[episodes] count > 0`:
1. records `episodes.demos` scripted demos into `episodes.demos_dir` if fewer are there;
2. builds the motion plan at `plan.path` if it is missing (or `episodes.rebuild_plan`);
3. runs `count` episodes on new seeds (`first_seed + k`, never a demo's seed), each with every
   actor in this process over the bus, until the plan ends or `max_seconds` of simulated
   time pass, and scores the task;
4. prints one line per episode, the success rate, the median placement error, latency and
   where the Rerun recordings are; the last line is one JSON object.

The effective config goes to `<runs_dir>/sim_<task>/config.json`. Each episode also writes
its outcome record (`EpisodeOutcome`: seed, success, plan outcome and
reason, sim seconds, scores, the plan's digest, a digest of the final physics state) to
`<runs_dir>/sim_<task>/episode_<seed>/outcome.json`, and the run writes them all with the
summary to `<runs_dir>/sim_<task>/summary.json`. Nothing in a record depends on the wall
clock: the same commit, config and seed give the same record on any load (tested), which
is how a change that must not alter behaviour is checked.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import msgspec
import numpy as np

from robotap.atomic import remove_stale_temporaries, write_atomic
from robotap.config import plan_path
from robotap.messages import PlanOutcome
from robotap.motion_plan import plan_digest
from robotap.sim.config import EpisodesSection  # noqa: F401 (re-exported)
from robotap.sim.oracle import OracleTracker

if TYPE_CHECKING:
    from robotap.config import RuntimeConfig



class EpisodeOutcome(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One evaluation episode's outcome record (`outcome.json`).

    plan_outcome: "succeeded" / "failed" as the sequencer reported it, "running" if the
        episode ran out of time first.
    sim_seconds: simulated seconds from reset to the end of the plan (settling excluded).
    score: the task's own figures (mm, N), exactly as the task computed them.
    plan_digest: `motion_plan.plan_digest` of the plan the episode ran.
    state_digest: sha256 of the final physics state (time, qpos, qvel, act), bytes exact:
        two episodes that agree on it ended in the same world.
    peak_force_n: the largest force on any axis the F/T sensor read during the episode (N,
        tared at its start): above a real Panda's collision threshold (30 N) its reflex would
        have stopped the arm (`sim.collision_force_n` emulates it).
    recording: the episode's .rrd (a path, not part of the behaviour).
    """

    seed: int
    success: bool
    plan_outcome: PlanOutcome
    reason: str
    sim_seconds: float
    score: dict[str, float]
    plan_digest: str = ""
    state_digest: str = ""
    peak_force_n: float = 0.0
    recording: str = ""

    def behaviour(self) -> dict:
        """The record without its recording path: what must be identical between two runs of
        the same commit, config and seed."""
        out = msgspec.structs.asdict(self)
        out.pop("recording")
        return out


def physics_state_digest(physics) -> str:
    """sha256 of the physics state that decides what happens next (bytes exact)."""
    h = hashlib.sha256()
    d = physics.data
    for arr in (np.asarray([d.time]), d.qpos, d.qvel, d.act):
        h.update(np.ascontiguousarray(arr, np.float64).tobytes())
    return h.hexdigest()


def demos_dir(cfg: RuntimeConfig) -> Path:
    """`episodes.demos_dir` (default demos/<task>); on a robot other than the gantry, its
    `<robot>/` subfolder: the same config teaches each robot from its own demos."""
    folder = Path(cfg.episodes.demos_dir or f"demos/{cfg.sim.task}")
    return folder if cfg.sim.robot == "gantry" else folder / cfg.sim.robot


def ensure_demos(cfg: RuntimeConfig) -> list[Path]:
    """The demo files, recording the missing ones with the scripted demonstrator.

    A demo recorded from another scene, sim config or script revision (its metadata's
    `generator`) is moved to `<demos_dir>/stale/<its digest>/` and recorded again: a plan
    built from it would teach the robot a scene that no longer exists."""
    from robotap.demo_format import DemoFormatError, list_demos, read_demo_metadata, write_demo
    from robotap.progress import Progress
    from robotap.sim.demonstrator import episode_to_demo, generator_signature, run_episode
    from robotap.sim.physics import build_world
    from robotap.sim.tasks import make_task

    folder = demos_dir(cfg)
    for stale in remove_stale_temporaries(folder) + remove_stale_temporaries(plan_path(cfg).parent):
        print(f"removed {stale}: left by a write that was killed", flush=True)
    task = make_task(cfg.sim.task)
    physics = build_world(cfg.sim, task.add_objects)
    signature = generator_signature(physics, task.name)
    have = []
    for path in list_demos(folder) if folder.exists() else []:
        try:
            generator = read_demo_metadata(path).generator
        except DemoFormatError as exc:
            generator = f"unreadable ({exc})"
        if generator == signature:
            have.append(path)
            continue
        stale = folder / "stale" / (generator.split(":")[-1] if generator.startswith("sim:")
                                    else "unknown") / path.name
        stale.parent.mkdir(parents=True, exist_ok=True)
        path.replace(stale)
        print(f"{path}: recorded by {generator or 'an older robotap'}, this scene is "
              f"{signature}; moved to {stale}", flush=True)
    if len(have) >= cfg.episodes.demos:
        physics.close()
        return have[: cfg.episodes.demos]
    seed = cfg.episodes.demo_seed
    written = list(have)
    # A demo takes tens of seconds: off a terminal, a line for each.
    bar = Progress(cfg.episodes.demos, f"recording {cfg.sim.task} demos", "demos",
                   stream=sys.stdout, every_s=0.0)
    bar.update(len(have), "already recorded" if have else "")
    tries = 0
    while len(written) < cfg.episodes.demos:
        path = folder / f"{cfg.sim.task}_{seed:04d}.npz"
        if path not in written:
            result = run_episode(physics, task, seed, render=True)
            tries += 1
            if result.success:
                written.append(write_demo(path, episode_to_demo(result, physics)))
                bar.update(len(written), f"seed {seed}")
            if tries > 3 * cfg.episodes.demos:
                raise RuntimeError(f"the scripted demonstrator failed {tries - len(written)} "
                                   f"times on {cfg.sim.task}; no plan can be built")
        seed += 1
    bar.close()
    physics.close()
    return sorted(written)


def ensure_plan(cfg: RuntimeConfig, demo_paths: list[Path], tracker):
    """The plan at `plan_path(cfg)`, built anew if missing, asked for, or made with another
    tracker than the one configured now (a plan's query features are the tracker's own), with
    other `[planning]` settings or selection, or older than one of its demos."""
    from robotap.motion_plan import PlanFileError, load_plan, save_plan
    from robotap.planning.build import planning_settings
    from robotap.sim.evaluation.plan_inputs import build_plan_for, selection_method

    path = plan_path(cfg)
    built_at = path.stat().st_mtime if path.exists() else None
    newer = [p for p in demo_paths if built_at is not None and p.stat().st_mtime > built_at]
    if newer:
        print(f"rebuilding {path}: {newer[0]} was recorded after it", flush=True)
    if path.exists() and not cfg.episodes.rebuild_plan and not newer:
        try:
            plan = load_plan(path)
        except PlanFileError as exc:
            print(f"rebuilding the plan: {exc}", flush=True)
        else:
            method = selection_method(cfg)
            wanted = planning_settings(cfg.planning, method)
            episodes_keys = {"selection", *method.settings}
            built = plan.task_config.get("planning")
            if (plan.tracker_backend, plan.tracker_fingerprint) != (tracker.name, tracker.fingerprint()):
                print(f"rebuilding {path}: it was made with tracker {plan.tracker_backend} "
                      f"({plan.tracker_fingerprint}), the config runs {tracker.name}", flush=True)
            elif built != wanted:
                changed = sorted(k for k in wanted if (built or {}).get(k) != wanted[k])
                named = [f"{'episodes' if k in episodes_keys else 'planning'}.{k}" for k in changed]
                print(f"rebuilding {path}: made with other planning settings "
                      f"({', '.join(named)})", flush=True)
            else:
                return plan, path, False
    plan = build_plan_for(demo_paths, cfg)
    save_plan(path, plan)
    return plan, path, True


def open_world_and_plan(cfg: RuntimeConfig, demo_paths: list[Path]):
    """The sim world, its tracker and the plan (built if needed, and said so): (world,
    tracker, plan)."""
    from robotap.drivers.sim.devices import SimWorld
    from robotap.tracking.factory import make_tracker

    world = SimWorld.create(cfg.sim)
    # The first colour and depth renders create GL contexts (a second or more on a loaded
    # CPU): do it now, not in the middle of an episode that other processes follow live.
    world.physics.render(cfg.sim.camera_width, cfg.sim.camera_height)
    world.physics.render_depth(cfg.sim.camera_width, cfg.sim.camera_height)
    tracker = make_tracker(cfg.tracker, world)
    plan, path, built = ensure_plan(cfg, demo_paths, tracker)
    print(f"plan {path} ({'built now' if built else 'cached'}): {len(plan.stages)} stages, "
          f"tracker {plan.tracker_backend}", flush=True)
    return world, tracker, plan


async def run_episodes(cfg: RuntimeConfig, actor_names: list[str]) -> int:
    demo_paths = ensure_demos(cfg)
    world, tracker, plan = open_world_and_plan(cfg, demo_paths)
    digest = plan_digest(plan)
    print(f"plan digest sha256:{digest}", flush=True)
    run_root = Path(cfg.runtime.runs_dir) / f"sim_{cfg.sim.task}"
    from robotap.runtime import effective_config_json

    write_atomic(run_root / "config.json", effective_config_json(cfg))
    outcomes: list[EpisodeOutcome] = []
    latencies: list[int] = []
    for k in range(cfg.episodes.count):
        seed = cfg.episodes.first_seed + k
        outcome = await run_one_episode(cfg, actor_names, world, tracker, plan, seed, run_root,
                                        latencies, digest)
        outcomes.append(outcome)
        write_atomic(run_root / f"episode_{seed:05d}" / "outcome.json",
                     msgspec.json.format(msgspec.json.encode(outcome)) + b"\n")
        score = ", ".join(f"{k2} {v:.1f}" for k2, v in outcome.score.items())
        print(f"episode {k + 1}/{cfg.episodes.count} seed {seed}: "
              f"{'SUCCESS' if outcome.success else 'FAILURE'} | plan {outcome.plan_outcome} "
              f"({outcome.reason}) | {outcome.sim_seconds:.1f} s sim | {score} | peak force "
              f"{outcome.peak_force_n:.1f} N", flush=True)
    world.physics.close()
    return summarize(cfg, outcomes, latencies, run_root, digest)


async def run_one_episode(cfg: RuntimeConfig, actor_names: list[str], world, tracker, plan,
                          seed: int, run_root: Path, latencies_ns: list[int] | None = None,
                          digest: str | None = None) -> EpisodeOutcome:
    """Reset `world` with `seed`, run every actor in `actor_names` over the bus until the plan
    ends or `episodes.max_seconds` of simulated time pass, let the scene settle, score it.
    The arm's command latencies are appended to `latencies_ns`. The world is left as the
    episode ended (callers may read more from it)."""
    from robotap.actor_registry import open_resources
    from robotap.runtime import run
    from robotap.sim.tasks.base import Task

    ep_cfg = msgspec.structs.replace(
        cfg, runtime=msgspec.structs.replace(cfg.runtime, duration_s=cfg.episodes.max_seconds))
    world.reset(seed)
    if isinstance(tracker, OracleTracker):
        tracker.begin_episode(seed)
    if cfg.sim.realtime:
        world.clock.pace_realtime()
    run_dir = run_root / f"episode_{seed:05d}"
    monitor = msgspec.structs.replace(cfg.monitor, path=f"episode_{seed:05d}.rrd")
    this_cfg = msgspec.structs.replace(ep_cfg, monitor=monitor)
    res = open_resources(this_cfg, actor_names, run_dir, world=world, plan=plan)
    res.tracker = tracker if "tracker" in actor_names else None
    t0 = world.clock.now_ns()
    observer = None
    if type(world.task).observe is not Task.observe:
        # A task scored along the way (press_slide's contact along the path) observes every
        # control period, as under the scripted demonstrator; the others are scored on the
        # final state and get no extra wake-ups (their episodes stay exactly as they were).
        observer = asyncio.create_task(_observe_task(world, round(1e9 / cfg.sim.control_hz)))
    try:
        report = await run(this_cfg, actor_names, res, stop_on_protective_stop=True)
    finally:
        if observer is not None:
            observer.cancel()
    sim_s = (world.clock.now_ns() - t0) / 1e9
    # Let the scene come to rest with the arm stopped before scoring.
    world.clock.advance_to(world.clock.now_ns() + int(cfg.episodes.settle_s * 1e9))
    seq = report.actors.get("sequencer")
    arm = report.actors.get("arm")
    monitor_actor = report.actors.get("monitor")
    if arm is not None and latencies_ns is not None:
        latencies_ns += list(arm.latencies_ns)
    plan_outcome: PlanOutcome = report.plan_outcome or getattr(seq, "outcome", "running")
    return EpisodeOutcome(
        seed=seed, success=bool(world.task.success(world.physics)),
        plan_outcome=plan_outcome,
        reason=report.plan_reason or getattr(seq, "reason", "") or report.stop_reason,
        sim_seconds=sim_s,
        score={k2: float(v) for k2, v in world.task.score(world.physics).items()},
        plan_digest=plan_digest(plan) if digest is None else digest,
        state_digest=physics_state_digest(world.physics),
        peak_force_n=round(world.physics.peak_force_n, 3),
        recording=str(getattr(monitor_actor, "recording_path", "") or ""))


async def _observe_task(world, period_ns: int) -> None:
    """Call the task's `observe` every `period_ns` of simulated time until cancelled."""
    t = world.clock.now_ns()
    while True:
        t += period_ns
        await world.clock.sleep_until(t)
        world.task.observe(world.physics)


def summarize(cfg: RuntimeConfig, outcomes: list[EpisodeOutcome], latencies_ns: list[int],
              run_root: Path, digest: str = "") -> int:
    n = len(outcomes)
    k = sum(o.success for o in outcomes)
    errors = [o.score.get("placement_error_mm", math.nan) for o in outcomes]
    finite = [e for e in errors if math.isfinite(e)]
    median_err = float(np.median(finite)) if finite else None
    lat_ms = np.asarray(latencies_ns, np.float64) / 1e6
    p99 = float(np.percentile(lat_ms, 99)) if lat_ms.size else None
    print(f"\n{cfg.sim.task} with the {cfg.tracker.backend} tracker: {k}/{n} episodes succeeded "
          f"({100.0 * k / max(n, 1):.0f}%)")
    if median_err is not None:
        print(f"placement error: median {median_err:.1f} mm over {len(finite)} episodes")
    # Every task's own scores too (stack offset, insertion depth, path and force errors).
    score_medians = {}
    for key in sorted({key for o in outcomes for key in o.score}):
        values = [o.score[key] for o in outcomes if math.isfinite(o.score.get(key, math.nan))]
        if values:
            score_medians[key] = round(float(np.median(values)), 2)
            if key != "placement_error_mm":
                print(f"{key}: median {score_medians[key]} over {len(values)} episodes")
    if p99 is not None:
        print(f"latency frame -> arm command (tracker compute excluded): "
              f"p50 {np.percentile(lat_ms, 50):.2f} ms, p99 {p99:.2f} ms over {lat_ms.size} commands")
    recs = [o.recording for o in outcomes if o.recording]
    if recs:
        print(f"Rerun recordings: {run_root}/episode_*/ (view: rerun {recs[0]})")
    summary = {
        "task": cfg.sim.task, "robot": cfg.sim.robot, "tracker": cfg.tracker.backend,
        "episodes": n, "successes": k,
        "success_rate": round(k / n, 4) if n else None,
        "placement_error_mm_median": None if median_err is None else round(median_err, 2),
        "latency_ms_p99": None if p99 is None else round(p99, 3),
        "latency_ms_p50": None if p99 is None else round(float(np.percentile(lat_ms, 50)), 3),
        "score_medians": score_medians,
        "perception_latency_s": cfg.sim.perception_latency_s,
        "first_seed": cfg.episodes.first_seed,
        "plan_digest": digest,
    }
    write_atomic(run_root / "summary.json", msgspec.json.format(msgspec.json.encode(
        {**summary, "outcomes": outcomes})) + b"\n")
    print(json.dumps(summary))
    return 0


def main_episodes(cfg: RuntimeConfig, actor_names: list[str]) -> int:
    return asyncio.run(run_episodes(cfg, actor_names))
