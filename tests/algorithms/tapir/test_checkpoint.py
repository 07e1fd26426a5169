"""The checkpoint loader and the recipe weights against the reference parameter lists."""

from __future__ import annotations

import fractions
import json
from pathlib import Path

import numpy as np
import pytest

from robotap.algorithms.tapir import fixture_weights, parameters
from robotap.algorithms.tapir.config import RELEASED_CHECKPOINTS, TapirConfig
from robotap.tracking import tapir_checkpoint as checkpoint
from robotap.tracking.tapir_checkpoint import CheckpointError

MODELS = {
    "causal_tapir": "causal_tapir_checkpoint.npy",
    "causal_bootstapir": "causal_bootstapir_checkpoint.npy",
    "tapir_offline": "tapir_checkpoint_panning.npy",
    "bootstapir_offline": "bootstapir_checkpoint_v2.npy",
}
SMALL = TapirConfig(True, 1, False, 20.0)


@pytest.mark.parametrize("model", sorted(MODELS))
def test_parameter_list_and_recipe_match_reference(tapir_specs: Path, model: str) -> None:
    spec = json.loads((tapir_specs / f"params_{model}.json").read_text())
    config = RELEASED_CHECKPOINTS[MODELS[model]]
    shapes = parameters.parameter_shapes(config)
    assert set(shapes) == set(spec["params"])
    assert len(shapes) == spec["num_arrays"]
    assert sum(int(np.prod(s)) for s in shapes.values()) == spec["num_params"]
    for key, entry in spec["params"].items():
        assert shapes[key] == tuple(entry["shape"]), key
        a = fixture_weights.recipe_array(key, shapes[key])
        assert a.dtype == np.float32
        np.testing.assert_allclose(a.ravel()[:3], entry["recipe_first3"], rtol=0, atol=0, err_msg=key)
        assert float(a.astype(np.float64).sum()) == pytest.approx(entry["recipe_sum"], rel=1e-12, abs=1e-12), key


@pytest.fixture(scope="module")
def small_tree() -> dict:
    return fixture_weights.recipe_params(parameters.parameter_shapes(SMALL))


def _save(path: Path, tree: dict, **extra) -> Path:
    checkpoint.save_checkpoint(path, tree)
    if extra:
        data = np.load(path, allow_pickle=True).item()
        data.update(extra)
        np.save(path, np.array(data, dtype=object), allow_pickle=True)
    return path


def test_file_name_selects_causal_and_weights_select_the_rest(tmp_path: Path, small_tree: dict) -> None:
    causal = checkpoint.load_checkpoint(_save(tmp_path / "causal_tapir_checkpoint.npy", small_tree))
    assert causal.config == TapirConfig(True, 1, False, 20.0)
    assert causal.variant == "causal_tapir"
    offline = checkpoint.load_checkpoint(_save(tmp_path / "my_tapir.npy", small_tree))
    assert offline.config.use_causal_conv is False
    forced = checkpoint.load_checkpoint(tmp_path / "my_tapir.npy", variant="causal_tapir")
    assert forced.config.use_causal_conv is True
    assert forced.sha256 == offline.sha256
    assert forced.fingerprint != offline.fingerprint  # same file, different variant
    with pytest.raises(CheckpointError, match="not 'causal_bootstapir'"):
        checkpoint.load_checkpoint(tmp_path / "my_tapir.npy", variant="causal_bootstapir")


def test_pyramid_level_is_inferred_from_the_mixer_width(tmp_path: Path) -> None:
    level0 = TapirConfig(False, 0, False, 20.0)
    tree = fixture_weights.recipe_params(parameters.parameter_shapes(level0))
    ck = checkpoint.load_checkpoint(_save(tmp_path / "tapir_checkpoint_panning.npy", tree))
    assert ck.config.pyramid_level == 0 and ck.config.mixer_input_dim == 486


def test_unused_entries_and_training_keys_are_ignored(tmp_path: Path, small_tree: dict) -> None:
    tree = {m: dict(e) for m, e in small_tree.items()}
    tree["tapir/~/regression_hid"] = {"w": np.zeros((3, 3), np.float32), "note": "anything"}
    # Foreign classes (optimiser state in training checkpoints) load as inert placeholders.
    opt_state = {"m": np.zeros(2), "lr": fractions.Fraction(1, 3)}
    path = _save(tmp_path / "causal_x.npy", tree, opt_state=opt_state, global_step=np.int64(7))
    ck = checkpoint.load_checkpoint(path)
    assert ck.unused == ["tapir/~/regression_hid/note", "tapir/~/regression_hid/w"]
    assert "tapir/~/regression_hid" not in ck.params


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda t: t["tapir/~/occlusion_out"].pop("b"), "missing parameter tapir/~/occlusion_out/b"),
        (
            lambda t: t["tapir/~/pips_mlp_mixer/block_3/mlp2_up"].__setitem__("w", np.zeros((512, 1024), np.float32)),
            r"tapir/~/pips_mlp_mixer/block_3/mlp2_up/w has shape \(512, 1024\), expected \(512, 2048\)",
        ),
        (
            lambda t: t["tapir/~/cost_volume_regression_1"].__setitem__("b", np.full(16, np.nan, np.float32)),
            "cost_volume_regression_1/b contains non-finite",
        ),
        (
            lambda t: t["tapir/~/pips_mlp_mixer/linear"].__setitem__("w", np.zeros((500, 512), np.float32)),
            "mixer input width 500",
        ),
    ],
)
def test_mismatch_names_the_first_bad_entry(tmp_path: Path, small_tree: dict, mutate, message: str) -> None:
    tree = {m: dict(e) for m, e in small_tree.items()}
    mutate(tree)
    path = _save(tmp_path / "causal_bad.npy", tree)
    with pytest.raises(CheckpointError, match=message):
        checkpoint.load_checkpoint(path)


def test_truncated_or_foreign_files_never_load(tmp_path: Path, small_tree: dict) -> None:
    good = _save(tmp_path / "causal_good.npy", small_tree)
    data = good.read_bytes()
    for cut in (len(data) - 1, len(data) // 2, 200):
        bad = tmp_path / f"causal_cut{cut}.npy"
        bad.write_bytes(data[:cut])
        with pytest.raises(CheckpointError, match="truncated or corrupt|not a .npy"):
            checkpoint.load_checkpoint(bad)
    plain = tmp_path / "causal_plain.npy"
    np.save(plain, np.zeros((3, 4), np.float32))
    with pytest.raises(CheckpointError, match="0-d object array"):
        checkpoint.load_checkpoint(plain)
    junk = tmp_path / "causal_junk.npy"
    junk.write_bytes(b"PK\x03\x04 not numpy")
    with pytest.raises(CheckpointError, match="not a .npy"):
        checkpoint.load_checkpoint(junk)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        checkpoint.load_checkpoint(tmp_path / "missing.npy")
    no_params = tmp_path / "causal_noparams.npy"
    np.save(no_params, np.array({"state": {}}, dtype=object), allow_pickle=True)
    with pytest.raises(CheckpointError, match="no 'params'"):
        checkpoint.load_checkpoint(no_params)


def test_restricted_unpickler_does_not_run_foreign_code(tmp_path: Path, small_tree: dict) -> None:
    import os
    import pickle

    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    path = tmp_path / "causal_evil.npy"
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": ()})
        pickle.dump({"params": {m: dict(e) for m, e in small_tree.items()}, "evil": Evil()}, f, protocol=3)
    ck = checkpoint.load_checkpoint(path)
    assert not marker.exists()
    assert ck.config.variant == "causal_tapir"


def test_haiku_flatmapping_checkpoints_load_without_haiku(tmp_path: Path, small_tree: dict) -> None:
    """Older haiku pickled params as `haiku._src.data_structures.FlatMapping(dict)`."""
    import pickle
    import sys
    import types

    names = ["haiku", "haiku._src", "haiku._src.data_structures"]
    fake = {n: types.ModuleType(n) for n in names}

    class FlatMapping(dict):
        def __reduce__(self):
            return FlatMapping, (dict(self),)

    FlatMapping.__module__ = "haiku._src.data_structures"
    FlatMapping.__qualname__ = "FlatMapping"
    fake["haiku._src.data_structures"].FlatMapping = FlatMapping
    saved = {n: sys.modules.get(n) for n in names}
    sys.modules.update(fake)
    try:
        params = FlatMapping({m: FlatMapping(e) for m, e in small_tree.items()})
        path = tmp_path / "causal_old_haiku.npy"
        with open(path, "wb") as f:
            np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": ()})
            pickle.dump(np.array({"params": params, "state": FlatMapping({})}, dtype=object), f, protocol=3)
    finally:
        for n, m in saved.items():
            if m is None:
                sys.modules.pop(n, None)
            else:
                sys.modules[n] = m
    assert "haiku" not in sys.modules or saved["haiku"] is not None
    ck = checkpoint.load_checkpoint(path)
    assert ck.variant == "causal_tapir"
    key = "tapir/~/occlusion_out"
    np.testing.assert_array_equal(ck.params[key]["w"], small_tree[key]["w"])


def test_default_checkpoint_dir_honours_env(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.setenv("ROBOTAP_CHECKPOINT_DIR", str(tmp_path))
    assert checkpoint.default_checkpoint_dir() == tmp_path
    monkeypatch.delenv("ROBOTAP_CHECKPOINT_DIR")
    assert checkpoint.default_checkpoint_dir() == Path("~/.cache/robotap/checkpoints").expanduser()
