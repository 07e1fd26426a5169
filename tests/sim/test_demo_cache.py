"""Recorded sim demos are tied to the scene that made them: `ensure_demos` keeps the ones the
current scene, config and scripts would record, and moves the others aside before recording
them again; a plan older than its demos is rebuilt."""

import textwrap
from pathlib import Path

import msgspec

from robotap.config import RuntimeConfig
from robotap.config_loader import load_config
from robotap.demo_format import list_demos, read_demo, read_demo_metadata, write_demo
from robotap.sim.config import SimConfig
from robotap.sim.demonstrator import generator_signature
from robotap.sim.evaluation.episodes import ensure_demos
from robotap.sim.physics import build_world
from robotap.sim.tasks import make_task

REPO = Path(__file__).resolve().parents[2]


def _config(tmp_path: Path, width: int = 64, height: int = 48) -> RuntimeConfig:
    path = tmp_path / "run.toml"
    path.write_text(textwrap.dedent(f"""
        include = ["{REPO}/configs/sim_pick_place.toml"]
        [sim]
        camera_width = {width}
        camera_height = {height}
        [episodes]
        demos = 1
        demos_dir = "{tmp_path}/demos"
    """))
    return load_config(path, RuntimeConfig)


def _signature(width: int, height: int) -> str:
    task = make_task("pick_place")
    physics = build_world(SimConfig(task="pick_place", camera_width=width, camera_height=height),
                          task.add_objects)
    try:
        return generator_signature(physics, task.name)
    finally:
        physics.close()


def test_signature_is_stable_and_follows_the_scene():
    assert _signature(64, 48) == _signature(64, 48)
    assert _signature(64, 48) != _signature(80, 60)


def test_ensure_demos_keeps_current_demos_and_rerecords_stale_ones(tmp_path):
    cfg = _config(tmp_path)
    [path] = ensure_demos(cfg)
    meta = read_demo_metadata(path)
    assert meta.generator.startswith("sim:pick_place:")
    stamp = path.stat().st_mtime_ns
    assert ensure_demos(cfg) == [path] and path.stat().st_mtime_ns == stamp  # kept as is

    # The same file as an older robotap (or another scene) would have written it.
    demo = read_demo(path)
    write_demo(path, type(demo)(msgspec.structs.replace(demo.metadata, generator="sim:x:0"),
                                demo.frames))
    [again] = ensure_demos(cfg)
    assert again == path and read_demo_metadata(path).generator == meta.generator
    assert list_demos(tmp_path / "demos" / "stale" / "0") == [
        tmp_path / "demos" / "stale" / "0" / path.name]  # moved aside, not deleted

    # Another camera size is another scene: the demo is recorded again at that size.
    [small] = ensure_demos(_config(tmp_path, 80, 60))
    assert read_demo(small).frames.shape[1:3] == (60, 80)
