"""Deterministic test weights for TAPIR (SPEC §16): pure numpy, independent of any checkpoint.

Every array has its own generator, seeded with the CRC32 of its `"<module>/<name>"` key, so the
tree is the same whatever the order. These are the weights the reference fixtures were made
with; they are not trained weights.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping

import numpy as np

from robotap.algorithms.tapir.parameters import split_key


def recipe_array(key: str, shape: tuple[int, ...]) -> np.ndarray:
    """The float32 array the recipe gives `key` (`"<module>/<name>"`) of `shape`."""
    module, name = split_key(key)
    rng = np.random.default_rng(zlib.crc32(key.encode("utf-8")))
    z = rng.standard_normal(size=shape, dtype=np.float64)
    if name == "w":
        v = z / np.sqrt(float(np.prod(shape[:-1])))
        if "cost_volume_regression" in module:
            v = np.abs(v)
    elif name == "scale":
        v = 1.0 + 0.02 * z
    elif name in ("b", "offset"):
        v = 0.02 * z
    else:
        raise ValueError(f"recipe: no rule for parameter name {name!r} ({key})")
    return v.astype(np.float32)


def recipe_params(shapes: Mapping[str, tuple[int, ...]]) -> dict[str, dict[str, np.ndarray]]:
    """The checkpoint tree `{module: {name: float32 array}}` for every key of `shapes`."""
    tree: dict[str, dict[str, np.ndarray]] = {}
    for key, shape in shapes.items():
        module, name = split_key(key)
        tree.setdefault(module, {})[name] = recipe_array(key, tuple(shape))
    return tree
