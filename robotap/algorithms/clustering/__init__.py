"""Rigid-motion clustering of point tracks (paper Sec. "Clustering", Appendix "Clustering
Implementation Details"): `cluster_tracks(tracks, visible, image_size, max_clusters)`."""

from robotap.algorithms.clustering.fit import (
    ClusterMotions,
    ClusterParams,
    ClusterResult,
    assign_to_clusters,
    cluster_tracks,
)

__all__ = ["ClusterMotions", "ClusterParams", "ClusterResult", "assign_to_clusters",
           "cluster_tracks"]
