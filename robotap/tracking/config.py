"""The `[tracker]` table: which backend and its settings. Light: no tracker code loads."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from robotap.sim.config import OracleConfig
from robotap.tracking.config_classical import ClassicalTrackerConfig
from robotap.tracking.config_tapir import TapirTrackerConfig


class TrackerSection(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """backend: `classical` (no weights; the default), `tapir` (needs `checkpoint`), or
    `oracle` (simulation only: ground truth through the sim, with optional noise).
    checkpoint: path to an official TAPIR `.npy` checkpoint (relative: under
    $ROBOTAP_CHECKPOINT_DIR or ~/.cache/robotap/checkpoints). variant: override the variant
    inferred from the file name. tapir: the TAPIR tracker's settings (`[tracker.tapir]`:
    point buckets, precision, the resolution it runs at).
    """

    backend: Literal["classical", "tapir", "oracle"] = "classical"
    checkpoint: str = ""
    # The checkpoint file's sha256 (hex): a file with other bytes is refused ("" = any).
    checkpoint_sha256: Annotated[str, msgspec.Meta(pattern=r"^([0-9a-fA-F]{64})?$")] = ""
    variant: str = ""
    classical: ClassicalTrackerConfig = ClassicalTrackerConfig()
    tapir: TapirTrackerConfig = TapirTrackerConfig()
    oracle: OracleConfig = OracleConfig()
