"""The paper's active-point selection on simulated pick_place demos, scored with the sim's
ground truth (the body under each query point): the demo's default plan path, small."""

import textwrap
from pathlib import Path

import numpy as np
import pytest

from robotap.config import RuntimeConfig
from robotap.config_loader import load_config
from robotap.demo_format import read_demo
from robotap.drivers.sim.devices import SimWorld
from robotap.planning.build import (
    build_plan_from_files,
    plan_segments,
    segment_anchors,
    segment_blocks,
)
from robotap.planning.dense_tracking import track_demos
from robotap.planning.selection import paper_selector
from robotap.sim.evaluation.episodes import ensure_demos
from robotap.sim.evaluation.reference_selection import (
    query_bodies,
    stage_bodies,
    tracked_on_body,
)
from robotap.tracking.factory import make_tracker

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_paper_selection_puts_each_stage_on_its_object(tmp_path):
    cfg_path = tmp_path / "run.toml"
    cfg_path.write_text(textwrap.dedent(f"""
        include = ["{REPO}/configs/sim_pick_place.toml"]
        [sim]
        camera_width = 320
        camera_height = 240
        [tracker]
        backend = "oracle"
        [planning]
        cache_dir = "{tmp_path}/cache"
        densify_points = 64
        [planning.dense]
        points = 768
        [planning.cluster]
        steps_per_phase = 60
        refine_steps = 150
        restarts = 1
        frame_stride = 4
        max_points = 512
        loss_frames = 64
        train_centroids = false
        [episodes]
        selection = "paper"
        demos = 3
        demos_dir = "{tmp_path}/demos"
    """))
    cfg = load_config(cfg_path, RuntimeConfig)
    paths = ensure_demos(cfg)
    demos = [read_demo(p) for p in paths]
    world = SimWorld.create(cfg.sim)
    tracker = make_tracker(cfg.tracker, world)
    for demo in demos:
        tracker.register_demo(demo)
    segments = plan_segments(demos, [p.stem for p in paths], cfg.planning)
    dense = track_demos(demos, tracker, cfg.planning.dense, Path(cfg.planning.cache_dir),
                        anchors=segment_anchors(segments, demos))
    select = paper_selector(dense, demos, cfg.planning)
    bodies = query_bodies(world, demos, dense)
    for s in range(len(segments.segments)):
        chosen = select(*segment_blocks(segments, dense, s), s)
        if s >= 2 and chosen.size == 0:
            continue  # the retreat after the release is optional (the builder drops it)
        wanted = [world.physics.model.body(b).id for b in stage_bodies(world, s)]
        on = np.isin(bodies[chosen], wanted)
        assert chosen.size >= cfg.planning.min_points, (s, select.report[s])
        assert on.mean() >= 0.9, (s, on.mean(), select.report[s])
        # The oracle's tracks follow the points' bodies, so where the tracks go (the body under
        # each tracked position, mid-segment) agrees with where they were queried.
        middle = [at[len(at) // 2].round().astype(int) for at in segments.resampled[s]]
        hit, seen = tracked_on_body(world, demos, dense, middle, chosen, wanted)
        assert seen >= len(demos) * cfg.planning.min_points // 2, (s, seen)
        assert hit / seen >= 0.9, (s, hit, seen)
    # The whole build (densify, assign the extra points, targets) on the same caches.
    plan = build_plan_from_files(paths, cfg, tracker, progress=False)
    assert plan.task_config["planning"]["selection"] == "paper"
    assert sum(type(st).__name__ == "ServoStage" for st in plan.stages) >= 2
