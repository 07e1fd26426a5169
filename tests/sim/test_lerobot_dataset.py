"""robotap demos -> LeRobotDataset v3.0 -> robotap demos: bit for bit, and the plan built from
the imported demos has the digest of the plan built from the originals. The layout is checked
against LeRobot's v3.0 conventions; a dataset robotap did not write imports with a named
gripper feature; video features (PyAV) round-trip exactly when lossless and within a measured
PSNR when not; a v2 dataset or a video that lacks a frame is refused with the reason."""

import json
from pathlib import Path

import msgspec
import numpy as np
import pyarrow as pa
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
             'episodes.selection="ground_truth"', "planning.dense.points=256"]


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
    from robotap.sim.evaluation.plan_inputs import build_plan_for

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
    with pytest.raises(DatasetError, match="no video_path"):
        import_lerobot(ds)
    info["codebase_version"] = "v2.1"
    (ds / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="v2.1"):
        import_lerobot(ds)


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def test_video_features_lossless_exact_and_lossy_measured(demos, tmp_path):
    originals = [read_demo(p) for p in list_demos(demos)]
    ds = export_lerobot(originals, tmp_path / "lossless", video="h264-lossless")
    info = json.loads((ds / "meta/info.json").read_text())
    camera = info["features"]["observation.images.wrist"]
    assert camera["dtype"] == "video" and camera["info"]["video.codec"] == "h264"
    assert info["video_path"].startswith("videos/{video_key}/")
    assert (ds / "videos/observation.images.wrist/chunk-000/file-001.mp4").is_file()
    episodes = pq.read_table(ds / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["videos/observation.images.wrist/file_index"] for e in episodes] == [0, 1]
    assert "observation.images.wrist" not in pq.read_table(
        ds / "data/chunk-000/file-000.parquet").column_names
    imported = import_lerobot(ds)
    assert all(demo_bytes_equal(a, b) for a, b in zip(originals, imported, strict=True))

    lossy = export_lerobot(originals, tmp_path / "av1", video="av1")
    info = json.loads((lossy / "meta/info.json").read_text())
    assert info["features"]["observation.images.wrist"]["info"]["video.codec"] == "av1"
    back = import_lerobot(lossy)
    for a, b in zip(originals, back, strict=True):
        assert b.frames.shape == a.frames.shape
        assert 28.0 < _psnr(a.frames, b.frames) < float("inf")
        assert msgspec.msgpack.encode(a.metadata) == msgspec.msgpack.encode(b.metadata)


def test_a_video_without_the_datas_frames_is_refused_by_name(demos, tmp_path):
    [original] = [read_demo(p) for p in list_demos(demos)][:1]
    ds = export_lerobot([original], tmp_path / "ds", video="h264")
    data_file = ds / "data/chunk-000/file-000.parquet"
    table = pq.read_table(data_file)
    ts = table.column("timestamp").to_pylist()
    ts[5] += 0.05  # a row that points between two frames
    pq.write_table(table.set_column(table.column_names.index("timestamp"), "timestamp",
                                    pa.array(ts, pa.float32())), data_file)
    with pytest.raises(DatasetError, match=r"no frame of file-000.mp4 at 0\.55"):
        import_lerobot(ds)
    (ds / "videos/observation.images.wrist/chunk-000/file-000.mp4").unlink()
    with pytest.raises(DatasetError, match="file-000.mp4: no such file"):
        import_lerobot(ds)
    with pytest.raises(DatasetError, match="unknown video codec 'mpeg2'"):
        export_lerobot([original], tmp_path / "x", video="mpeg2")


def test_an_av1_export_leaves_the_process_scheduling_as_it_was(tmp_path):
    # SVT-AV1 makes the thread that starts it SCHED_FIFO 99 where it may (as root): found when
    # a suite's later CPU hogs, started from that thread, starved the whole machine.
    import os

    from robotap.tracking.video_codec import encode_video

    before = (os.sched_getscheduler(0), os.sched_getparam(0))
    frames = np.random.default_rng(0).integers(0, 255, (4, 32, 32, 3), dtype=np.uint8)
    encode_video(tmp_path / "x.mp4", frames, np.arange(4) / 10, "av1")
    assert (os.sched_getscheduler(0), os.sched_getparam(0)) == before
