"""Rigid-motion clustering of point tracks (paper Sec. "Clustering", Appendix "Clustering
Implementation Details"): `cluster_tracks(tracks, visible, image_size, max_clusters)`.

`ClusterParams` lives in `params.py` (no JAX); the fit is loaded on first use, so a config that
names the settings does not pay for JAX."""

from __future__ import annotations

from typing import Any

from robotap.algorithms.clustering.params import ClusterParams

__all__ = ["ClusterMotions", "ClusterParams", "ClusterResult", "assign_to_clusters",
           "cluster_tracks"]
_FIT = {"ClusterMotions", "ClusterResult", "assign_to_clusters", "cluster_tracks"}


def __getattr__(name: str) -> Any:
    if name in _FIT:
        from robotap.algorithms.clustering import fit

        return getattr(fit, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
