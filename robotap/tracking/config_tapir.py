"""The TAPIR tracker's settings (`[tracker.tapir]`), apart from its JAX code."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

_Bucket = Annotated[int, msgspec.Meta(ge=1, le=4096)]
_Side = Annotated[int, msgspec.Meta(ge=256, le=2048, multiple_of=8)]


class TapirTrackerConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """buckets: padded point-set sizes, ascending (the largest is the most points tracked).
    precision: `float32` (matches the reference) or `bfloat16` (matmul operands only; faster
    on CPUs with AMX/AVX512-BF16, deviation reported by `robotap-bench tracker`).
    resolution: [height, width] the online model runs at; camera frames are resized to it.
    [256, 256], TAPIR's training size, is one refinement resolution. Larger (multiples of 8)
    refines at every resolution from 256 up to it in turn, as the official model does on
    larger frames (SPEC §11): finer tracks for one more backbone pass and 4 more refinement
    iterations per extra resolution (480x480: two, about 2.4x the step's work). Query
    features are made at this resolution: a plan built with another one is refused.
    """

    buckets: tuple[_Bucket, ...] = (32, 64, 128, 256)
    precision: Literal["float32", "bfloat16"] = "float32"
    resolution: tuple[_Side, _Side] = (256, 256)
