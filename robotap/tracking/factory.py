"""Which tracker backend a run uses (the `[tracker]` table) and how to make it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from robotap.tracking.config import TrackerSection
from robotap.tracking.protocol import Tracker


def checkpoint_path(section: TrackerSection) -> Path:
    if not section.checkpoint:
        raise ValueError("tracker.backend = 'tapir' needs tracker.checkpoint (an official TAPIR "
                         "checkpoint .npy; see docs/checkpoints.md for where to download it)")
    from robotap.tracking.tapir_checkpoint import default_checkpoint_dir

    path = Path(section.checkpoint).expanduser()
    return path if path.is_absolute() else default_checkpoint_dir() / path


def make_tracker(section: TrackerSection, world: Any = None) -> Tracker:
    """A fresh tracker. `world`: the SimWorld (required by the oracle)."""
    if section.backend == "classical":
        from robotap.tracking.classical import ClassicalTracker

        return ClassicalTracker(section.classical)
    if section.backend == "oracle":
        if world is None:
            raise ValueError("tracker.backend = 'oracle' only works with devices.backend = 'sim'")
        from robotap.sim.oracle import OracleTracker

        return OracleTracker(world.physics, section.oracle)
    path = checkpoint_path(section)
    if not path.exists():
        raise ValueError(f"tracker.checkpoint {path} does not exist (see docs/checkpoints.md)")
    from robotap.tracking import tapir_backend

    return tapir_backend.TapirTracker.from_checkpoint(
        path, variant=section.variant or None, config=section.tapir,
        pinned_sha256=section.checkpoint_sha256)
