"""Loading (and writing) official TAPIR `.npy` checkpoints. File and environment I/O, so it
lives in tracking/, beside the backend that loads it; algorithms/tapir/ only maps the weights.

The file is `np.save` of a dict `{'params': {module: {name: array}}, 'state': {}, ...}` pickled
in a 0-d object array (SPEC §2). It is read with a restricted unpickler (only numpy arrays and
plain containers are built; anything else in e.g. `opt_state` becomes an inert placeholder), the
variant is inferred from the weights (SPEC §1), and every expected path and shape is checked:
a truncated, foreign or mismatched file raises `CheckpointError` naming the first problem.
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from robotap.algorithms.tapir.config import (
    VARIANTS,
    TapirConfig,
    pyramid_level_from_mixer_width,
    softmax_temperature_for,
)
from robotap.algorithms.tapir.parameters import (
    EXTRA,
    MIXER,
    parameter_shapes,
    prepare_params,
    split_key,
)
from robotap.atomic import atomic_path

DEFAULT_CHECKPOINT_DIR = Path("~/.cache/robotap/checkpoints")
CHECKPOINT_DIR_ENV = "ROBOTAP_CHECKPOINT_DIR"

# Official download locations (google-deepmind/tapnet README); see docs/checkpoints.md.
CHECKPOINT_URLS = {
    "causal_tapir_checkpoint.npy": "https://storage.googleapis.com/dm-tapnet/causal_tapir_checkpoint.npy",
    "causal_bootstapir_checkpoint.npy": "https://storage.googleapis.com/dm-tapnet/bootstap/causal_bootstapir_checkpoint.npy",
    "tapir_checkpoint_panning.npy": "https://storage.googleapis.com/dm-tapnet/tapir_checkpoint_panning.npy",
    "bootstapir_checkpoint_v2.npy": "https://storage.googleapis.com/dm-tapnet/bootstap/bootstapir_checkpoint_v2.npy",
}


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used, with the file and the first problem found."""


def default_checkpoint_dir() -> Path:
    """`$ROBOTAP_CHECKPOINT_DIR`, else `~/.cache/robotap/checkpoints`."""
    return Path(os.environ.get(CHECKPOINT_DIR_ENV) or DEFAULT_CHECKPOINT_DIR).expanduser()


class _Opaque:
    """Stand-in for any class outside the whitelist (never called, never trusted)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args = args

    def __setstate__(self, state: Any) -> None:
        self.state = state


_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("collections", "OrderedDict"),
}


def _plain_dict(*args: Any, **kwargs: Any) -> dict:
    return dict(*args, **kwargs)


# Haiku's immutable mappings pickle as `FlatMapping(dict)` / `frozendict(dict)`; checkpoints
# saved while haiku returned them hold those. They are read back as plain dicts, so loading
# needs no haiku.
_MAPPINGS = {"FlatMapping", "FlatMap", "frozendict"}


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED:
            return super().find_class(module, name)
        if module.split(".")[0] == "haiku" and name in _MAPPINGS:
            return _plain_dict
        return _Opaque


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def read_checkpoint_tree(path: Path) -> dict:
    """The dict inside an official checkpoint file; CheckpointError if it is not one."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read checkpoint ({e})") from e
    stream = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(stream)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(stream)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(stream)
    except Exception as e:  # noqa: BLE001 - any header problem means "not a .npy file"
        raise CheckpointError(f"{path}: not a .npy file ({e})") from e
    if dtype != np.dtype(object) or shape != ():
        raise CheckpointError(
            f"{path}: a TAPIR checkpoint is a pickled dict in a 0-d object array, "
            f"found an array of dtype {dtype} and shape {shape}"
        )
    try:
        obj = _RestrictedUnpickler(stream).load()
    except Exception as e:  # noqa: BLE001 - truncation shows as EOFError, UnpicklingError, ...
        raise CheckpointError(f"{path}: truncated or corrupt checkpoint ({type(e).__name__}: {e})") from e
    if stream.tell() != len(data):
        raise CheckpointError(f"{path}: {len(data) - stream.tell()} unexpected bytes after the checkpoint")
    tree = obj.item() if isinstance(obj, np.ndarray) and obj.shape == () else obj
    if not isinstance(tree, Mapping):
        raise CheckpointError(f"{path}: expected a dict at the top level, found {type(tree).__name__}")
    return dict(tree)


def infer_config(params: Mapping[str, Mapping[str, Any]], causal: bool, source: str = "checkpoint") -> TapirConfig:
    """Variant flags from the weights (SPEC §1); `causal` must come from elsewhere (file name)."""
    module = f"{MIXER}/linear"
    try:
        width = int(np.shape(params[module]["w"])[0])
    except (KeyError, IndexError, TypeError) as e:
        raise CheckpointError(f"{source}: missing parameter {module}/w (mixer input layer)") from e
    try:
        level = pyramid_level_from_mixer_width(width)
    except ValueError as e:
        raise CheckpointError(f"{source}: {module}/w: {e}") from e
    extra = any(m.startswith(EXTRA + "/") for m in params)
    return TapirConfig(
        use_causal_conv=causal,
        pyramid_level=level,
        extra_convs=extra,
        softmax_temperature=softmax_temperature_for(extra),
    )


def validate_params(
    params: Mapping[str, Mapping[str, Any]], config: TapirConfig, source: str = "checkpoint"
) -> list[str]:
    """Check every expected path, shape, dtype and finiteness; returns the unused keys.

    Raises CheckpointError naming the first (in sorted order) missing or mismatched entry.
    """
    expected = parameter_shapes(config)
    for key in sorted(expected):
        module, name = split_key(key)
        entries = params.get(module)
        if not isinstance(entries, Mapping) or name not in entries:
            raise CheckpointError(f"{source}: missing parameter {key} (expected shape {expected[key]})")
        value = entries[name]
        if not isinstance(value, np.ndarray):
            raise CheckpointError(f"{source}: parameter {key} is a {type(value).__name__}, not an array")
        if tuple(value.shape) != expected[key]:
            raise CheckpointError(
                f"{source}: parameter {key} has shape {tuple(value.shape)}, expected {expected[key]}"
            )
        if value.dtype.kind != "f":
            raise CheckpointError(f"{source}: parameter {key} has dtype {value.dtype}, expected float32")
        if not np.all(np.isfinite(value)):
            raise CheckpointError(f"{source}: parameter {key} contains non-finite values")
    present = {f"{m}/{n}" for m, entries in params.items() if isinstance(entries, Mapping) for n in entries}
    return sorted(present - set(expected))


class Checkpoint(msgspec.Struct, frozen=True, dict=True):
    """A validated checkpoint: where it came from, its hash, its variant, its raw tree."""

    path: str
    sha256: str
    config: TapirConfig
    params: dict
    unused: list[str]

    @property
    def variant(self) -> str:
        return self.config.variant

    @property
    def fingerprint(self) -> str:
        """sha256 of the file + variant: what query features made with it are tied to."""
        return f"tapir:{self.variant}:{self.sha256}"

    def model_params(self, dtype: Any = None) -> dict:
        """The pytree the model functions take (float32, or bfloat16 matmul kernels)."""
        import jax.numpy as jnp

        return prepare_params(self.params, self.config, jnp.float32 if dtype is None else dtype)


def load_checkpoint(path: str | os.PathLike, variant: str | None = None, causal: bool | None = None,
                    read_tree: Callable[[Path], dict] | None = None) -> Checkpoint:
    """Load and validate an official TAPIR/BootsTAPIR checkpoint.

    variant: one of `causal_tapir`, `causal_bootstapir`, `tapir`, `bootstapir`; it must agree with
    the weights (extra convs present or not) and sets causal mode. Without it, `causal` decides,
    and without that the file name does: `causal_*` files load as causal models.
    read_tree: how the file's dict is read (default `read_checkpoint_tree`, in this process;
    `robotap.tracking.checkpoint_isolation.read_tree_isolated` reads it in a child process).
    """
    p = Path(path).expanduser()
    if not p.is_file():
        raise CheckpointError(
            f"{p}: no such checkpoint file (download it as described in docs/checkpoints.md; "
            f"default folder {default_checkpoint_dir()})"
        )
    if variant is not None and variant not in VARIANTS:
        raise CheckpointError(f"{p}: unknown variant {variant!r}; expected one of {VARIANTS}")
    tree = (read_tree or read_checkpoint_tree)(p)
    params = tree.get("params")
    if not isinstance(params, Mapping):
        raise CheckpointError(f"{p}: no 'params' dict in the checkpoint (top-level keys {sorted(tree)})")
    if variant is not None:
        variant_causal = variant.startswith("causal_")
        if causal is not None and causal != variant_causal:
            raise CheckpointError(f"{p}: variant {variant!r} contradicts causal={causal}")
        causal = variant_causal
    elif causal is None:
        causal = p.name.startswith("causal_")
    config = infer_config(params, causal, str(p))
    if variant is not None and config.variant != variant:
        raise CheckpointError(
            f"{p}: the weights are a {config.family} model "
            f"({'with' if config.extra_convs else 'without'} extra convs), not {variant!r}"
        )
    unused = validate_params(params, config, str(p))
    # Keep exactly the expected arrays (as float32); unused entries may be anything.
    clean: dict[str, dict[str, np.ndarray]] = {}
    for key in parameter_shapes(config):
        module, name = split_key(key)
        clean.setdefault(module, {})[name] = np.asarray(params[module][name], dtype=np.float32)
    return Checkpoint(str(p), file_sha256(p), config, clean, unused)


def save_checkpoint(path: str | os.PathLike, params: Mapping[str, Mapping[str, np.ndarray]], state: Mapping | None = None) -> None:
    """Write `params` in the official format, atomically (temp file + os.replace)."""
    p = Path(path)
    tree = {"params": {m: dict(e) for m, e in params.items()}, "state": dict(state or {})}
    with atomic_path(p) as tmp, open(tmp, "wb") as f:
        np.save(f, np.array(tree, dtype=object), allow_pickle=True)
