"""A checkpoint can neither crash the process nor run code while it loads: its pickle is read in
a child process (robotap.tracking.checkpoint_isolation); corruptions, including the one-bit
dtype flip that segfaults numpy ('O8' -> 'M8'), are CheckpointErrors naming the file; a pinned
sha256 refuses changed bytes before anything is read."""

from pathlib import Path

import numpy as np
import pytest

from robotap.algorithms.tapir import fixture_weights, parameters
from robotap.algorithms.tapir.config import TapirConfig
from robotap.tracking import tapir_checkpoint as checkpoint
from robotap.tracking.checkpoint_isolation import check_pinned_sha256, read_tree_isolated
from robotap.tracking.tapir_checkpoint import CheckpointError, file_sha256, load_checkpoint

SMALL = TapirConfig(True, 1, False, 20.0)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "causal_tapir_checkpoint.npy"
    checkpoint.save_checkpoint(path, fixture_weights.recipe_params(parameters.parameter_shapes(SMALL)))
    return path


def test_the_isolated_reader_gives_the_same_weights(ckpt):
    inside = load_checkpoint(ckpt)
    isolated = load_checkpoint(ckpt, read_tree=read_tree_isolated)
    assert isolated.config == inside.config and isolated.fingerprint == inside.fingerprint
    for module, entries in inside.params.items():
        for name, a in entries.items():
            np.testing.assert_array_equal(isolated.params[module][name], a)


def test_a_dtype_flip_that_crashes_numpy_is_an_error_naming_the_file(ckpt, tmp_path):
    data = ckpt.read_bytes()
    assert b"O8" in data
    bad = tmp_path / "flipped.npy"
    bad.write_bytes(data.replace(b"O8", b"M8", 1))
    with pytest.raises(CheckpointError, match="flipped.npy"):
        load_checkpoint(bad, read_tree=read_tree_isolated)


def test_corrupted_checkpoints_are_errors_never_crashes(ckpt, tmp_path):
    data = ckpt.read_bytes()
    rng = np.random.default_rng(3)
    bad = tmp_path / "bad.npy"
    refused = 0
    for _ in range(6):
        b = bytearray(data)
        i = int(rng.integers(0, min(len(b), 4096)))  # the header and the pickle's start
        b[i] ^= 1 << int(rng.integers(8))
        bad.write_bytes(bytes(b))
        try:
            load_checkpoint(bad, read_tree=read_tree_isolated)
        except CheckpointError as exc:
            assert "bad.npy" in str(exc)
            refused += 1
    assert refused >= 1


def test_a_pinned_sha256_refuses_other_bytes(ckpt, tmp_path):
    check_pinned_sha256(ckpt, file_sha256(ckpt))
    check_pinned_sha256(ckpt, "")
    with pytest.raises(CheckpointError, match="is not the pinned"):
        check_pinned_sha256(ckpt, "0" * 64)
