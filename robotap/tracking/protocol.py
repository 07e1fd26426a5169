"""The one interface every point tracker offers: TAPIR, classical, and the sim oracle.

The tracker actor and the plan builder use only this. Query features are computed once,
possibly from frames of *other* videos (the demos), stored in motion plans, and then tracked
frame by frame in the live stream (cross-video queries, as TAPIR does).
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from robotap.query_features import QueryFeatures, concat_features, subset_features

__all__ = ["LogitTracker", "OfflineFeatureTracker", "OfflineTracker", "QueryFeatures",
           "RecordedStateTracker", "Tracker", "VideoTracker", "concat_features",
           "subset_features"]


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


# What some trackers can do beyond `Tracker`: each ability one Protocol, checked with
# isinstance where it is used (runtime_checkable checks the method's presence).

@runtime_checkable
class LogitTracker(Protocol):
    def step_logits(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As `Tracker.step`, with TAPIR's logits instead of a visibility: points [N, 2]
        float32 (x, y) px, occlusion_logits [N], expected_dist_logits [N] (for TAP-Vid)."""
        ...


@runtime_checkable
class VideoTracker(Protocol):
    def track_video(self, frames: np.ndarray, features: QueryFeatures, starts: np.ndarray,
                    own: np.ndarray, *, keypoints: Path | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Track a recorded video [T, H, W, 3], each point from its start frame `starts` [N]
        forward and backward (own [N] bool: the point was queried in this video). Returns
        points [N, T, 2] and visibility [N, T]. keypoints: a file where the tracker may keep
        what it detected in this video for a later call on it (the same tracks either way)."""
        ...


@runtime_checkable
class OfflineTracker(Protocol):
    def track_offline(self, frames: np.ndarray, queries: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Whole-video tracking: tracks [N, T, 2], occlusion and expected_dist logits [N, T]."""
        ...


@runtime_checkable
class OfflineFeatureTracker(Protocol):
    def track_features_offline(self, frames: np.ndarray, features: QueryFeatures,
                               queries: np.ndarray, own: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray]:
        """Track query features (made in any video) through a whole recorded video
        [T, H, W, 3] with an offline model: every frame at once, so each point is tracked
        forwards and backwards. own [N] bool: the point was queried in this video, at
        queries [N, 3] (t, y, x) px (read only where own). Returns points [N, T, 2] and
        visibility [N, T] in [0, 1]."""
        ...


@runtime_checkable
class BoundedTracker(Protocol):
    @property
    def max_queries(self) -> int:
        """The most points one query set may hold; callers with more track them in chunks."""
        ...


@runtime_checkable
class RecordedStateTracker(Protocol):
    def register_demo(self, demo) -> None:
        """Learn what the tracker needs of a recorded demo beyond its frames (the sim
        oracle: the physics state of every frame)."""
        ...
