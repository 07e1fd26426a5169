"""robotap demos -> LeRobotDataset v3.0 -> robotap demos: bit for bit, and the plan built from
the imported demos has the digest of the plan built from the originals. The layout is checked
against LeRobot's v3.0 conventions; a dataset robotap did not write imports with a named
gripper feature; a video-only or v2 dataset is refused with the reason."""

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from robotap.config import RuntimeConfig
from robotap.config_loader import load_config
from robotap.demo_format import list_demos, read_demo, write_demo
from robotap.lerobot_dataset import (
    META_COLUMN,
    DatasetError,
    demo_bytes_equal,
    export_lerobot,
    import_lerobot,
)
from robotap.motion_plan import plan_digest

REPO = Path(__file__).resolve().parents[2]
OVERRIDES = ["sim.camera_width=160", "sim.camera_height=120", 'tracker.backend="oracle"',
             'planning.selection="ground_truth"', "planning.dense.points=256"]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from robotap.sim.demonstrator import episode_to_demo, run_episode
    from robotap.sim.physics import build_world
    from robotap.sim.tasks import make_task

    cfg = load_config(REPO / "configs/sim_pick_place.toml", RuntimeConfig, OVERRIDES)
    task = make_task("pick_place")
    physics = build_world(cfg.sim, task.add_objects)
    folder = tmp_path_factory.mktemp("demos")
    for seed in (0, 1):
        write_demo(folder / f"pick_place_{seed:04d}.npz",
                   episode_to_demo(run_episode(physics, task, seed, render=True), physics))
    physics.close()
    return folder


@pytest.mark.slow
def test_export_import_is_exact_and_plans_the_same(demos, tmp_path):
    from robotap.sim.plan_inputs import build_plan_for

    originals = [read_demo(p) for p in list_demos(demos)]
    export_lerobot(originals, tmp_path / "ds")
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 2
    assert info["total_frames"] == sum(len(d) for d in originals)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["features"]["observation.images.wrist"]["dtype"] == "image"
    for f in ("meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet",
              "data/chunk-000/file-000.parquet"):
        assert (tmp_path / "ds" / f).exists(), f
    episodes = pq.read_table(tmp_path / "ds/meta/episodes/chunk-000/file-000.parquet")
    assert {"episode_index", "tasks", "length", "dataset_from_index", "dataset_to_index",
            "data/chunk_index", "data/file_index"} <= set(episodes.column_names)

    imported = import_lerobot(tmp_path / "ds")
    assert all(demo_bytes_equal(a, b) for a, b in zip(originals, imported, strict=True))
    back = tmp_path / "back"
    back.mkdir()
    for i, d in enumerate(imported):
        write_demo(back / f"pick_place_{i:04d}.npz", d)
    cfg = load_config(REPO / "configs/sim_pick_place.toml", RuntimeConfig,
                      [*OVERRIDES, f'planning.cache_dir="{tmp_path}/cache"'])
    first = build_plan_for(list_demos(demos), cfg, progress=False)
    again = build_plan_for(list_demos(back), cfg, progress=False)
    assert plan_digest(first) == plan_digest(again)


def test_a_foreign_dataset_needs_its_gripper_named_and_video_needs_pyav(demos, tmp_path):
    originals = [read_demo(p) for p in list_demos(demos)][:1]
    ds = export_lerobot(originals, tmp_path / "ds")
    ep_file = ds / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(ep_file)
    pq.write_table(table.drop_columns([META_COLUMN]), ep_file)  # as another tool writes it
    with pytest.raises(DatasetError, match="--gripper"):
        import_lerobot(ds)
    [demo] = import_lerobot(ds, gripper="observation.gripper_opening")
    assert np.array_equal(demo.frames, originals[0].frames)
    np.testing.assert_allclose(demo.array("gripper_opening"),
                               originals[0].array("gripper_opening"), atol=1e-6)
    assert demo.metadata.source == "lerobot"
    info = json.loads((ds / "meta/info.json").read_text())
    info["features"]["observation.images.wrist"]["dtype"] = "video"
    (ds / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="PyAV"):
        import_lerobot(ds)
    info["codebase_version"] = "v2.1"
    (ds / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="v2.1"):
        import_lerobot(ds)
