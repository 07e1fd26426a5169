"""Query features: a tracker's descriptors of N query points, as stored in motion plans and
handed to a live tracker (`robotap.tracking.protocol.Tracker.set_queries`). A schema, below
every layer that stores or reads them (plans, the plan builder, the trackers)."""

from __future__ import annotations

import msgspec
import numpy as np

from robotap.arrays import NDArray


class QueryFeatures(msgspec.Struct, frozen=True):
    """Backend-specific descriptors of N query points, storable in a plan.

    backend: backend name (`tapir`, `classical`, `oracle`, ...).
    fingerprint: what the features were made with (e.g. checkpoint sha256); a plan built with
        one fingerprint must refuse to run with another.
    count: N.
    arrays: named arrays, each with leading dimension N (backend-defined).
    """

    backend: str
    fingerprint: str
    count: int
    arrays: dict[str, NDArray]


def subset_features(features: QueryFeatures, index: np.ndarray) -> QueryFeatures:
    """The features of the points `index` ([K] int or [N] bool), in that order. Every backend
    keeps its per-point arrays with leading dimension N, so selection is backend-agnostic."""
    from robotap.arrays import pack, unpack

    idx = np.asarray(index)
    if idx.dtype == bool:
        if idx.shape != (features.count,):
            raise ValueError(f"mask of shape {idx.shape} for {features.count} query points")
        idx = np.flatnonzero(idx)
    if idx.size and (idx.min() < 0 or idx.max() >= features.count):
        raise ValueError(f"point index out of range for {features.count} query points")
    arrays = {}
    for key, value in features.arrays.items():
        a = unpack(value, what=f"QueryFeatures.arrays[{key!r}]")
        if a.shape[:1] != (features.count,):
            raise ValueError(f"QueryFeatures.arrays[{key!r}] has leading dimension {a.shape[:1]}, "
                             f"expected ({features.count},)")
        arrays[key] = pack(a[idx])
    return QueryFeatures(features.backend, features.fingerprint, int(idx.size), arrays)


def concat_features(parts: list[QueryFeatures]) -> QueryFeatures:
    """One query set from several (same backend and fingerprint, same array names)."""
    from robotap.arrays import pack, unpack

    if not parts:
        raise ValueError("concat_features needs at least one QueryFeatures")
    first = parts[0]
    for p in parts[1:]:
        if (p.backend, p.fingerprint) != (first.backend, first.fingerprint):
            raise ValueError(f"cannot join features of {p.backend}/{p.fingerprint} and "
                             f"{first.backend}/{first.fingerprint}")
        if set(p.arrays) != set(first.arrays):
            raise ValueError(f"feature arrays differ: {sorted(p.arrays)} vs {sorted(first.arrays)}")
    arrays = {k: pack(np.concatenate([unpack(p.arrays[k]) for p in parts], axis=0))
              for k in first.arrays}
    return QueryFeatures(first.backend, first.fingerprint, sum(p.count for p in parts), arrays)
