"""The one interface every point tracker offers: TAPIR, classical, and the sim oracle.

The tracker actor and the plan builder use only this. Query features are computed once,
possibly from frames of *other* videos (the demos), stored in motion plans, and then tracked
frame by frame in the live stream (cross-video queries, as TAPIR does).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from robotap.query_features import QueryFeatures, concat_features, subset_features

__all__ = ["QueryFeatures", "Tracker", "concat_features", "subset_features"]


@runtime_checkable
class Tracker(Protocol):
    name: str

    def fingerprint(self) -> str:
        """Identity of the model/weights/settings; stored in plans and checked on load."""
        ...

    def query_features(self, frames: np.ndarray, queries: np.ndarray) -> QueryFeatures:
        """Descriptors for query points.

        frames: [T, H, W, 3] uint8, the video the queries refer to.
        queries: [N, 3] float32, (t, y, x) with t a frame index and y, x pixels.
        """
        ...

    def set_queries(self, features: QueryFeatures) -> None:
        """Make `features` the tracked set; resets the online state of every point."""
        ...

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Track the current set in the next live frame.

        frame: [H, W, 3] uint8.
        Returns points [N, 2] float32 (x, y) pixels of `frame`, visibility [N] float32 in [0, 1].
        """
        ...
