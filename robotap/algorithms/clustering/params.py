"""The clustering's settings (`ClusterParams`), apart from the JAX code that uses them, so a
config can name them without loading JAX."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec


class ClusterParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Optimisation settings; defaults are the reference's (SPEC 10), except `fit_first`,
    `depth_penalty` and `point_fit`, which default to our fixes.

    steps_per_phase: optimiser steps between two split / delete events.
    learning_rate: Adam step (after global-norm clipping to `clip_norm`).
    warmup_steps: linear warm-up after each event (not before the first).
    low_visibility: points visible in at most this fraction of frames are not clustered.
    focal_length: f of the projection in [0, 1] image units.
    fork_noise: std of the perturbation that re-makes the forks after a split.
    loss_frames: frames drawn at random (among real ones) for each step's loss; the
        reference uses up to 1024. The networks always run on all frames.
    refine_steps: steps of plain fitting of the final clusters after the last deletion
        (0 = none, as in the reference; with max_clusters 1 a phase is always fitted).
    fit_first: fit one cluster for a phase before the first split, then fork it like every
        later split (not in the reference, whose first forks start far apart: one of them
        then explains every point and the other never gets a gradient, a dead cluster).
    depth_penalty: where the depth penalty acts: "reference" (Z outside [0.5, 2], which
        leaves most depths at the clamp, SPEC 12) or "clamp" (Z outside the clamp's own
        [-0.5, 1], so depth keeps its gradient and clusters can change scale).
    point_fit: weight of fitting each point's 3D hypotheses under every active cluster, with
        the transforms held (0 = the reference: only the assigned cluster's hypothesis
        learns, so points cannot migrate between clusters).
    train_centroids: also optimise the centroid bank and its time weights (the reference
        does); False freezes the bank at its data initialisation, so the encoder output is
        computed once (about 2x faster per step on CPU).
    restarts: independent fits (seeds seed, seed + 1, ...); the one whose final clusters
        explain the tracks best (lowest mean squared reprojection error per visible
        observation) is returned. All restarts share one compiled program. The fit falls
        into a local minimum (a body split in two, two bodies merged) on some seeds; its
        error then stays several times that of a correct segmentation, so the lowest error
        picks a good restart when one exists.
    frame_stride: cluster on every `frame_stride`-th frame of each episode only (1 = all).
        Rigid motion is smooth, so long demos lose little; cost per step and memory scale
        with the frames kept. Errors are then per visible kept frame.
    max_points: fit the network to at most this many of the points (drawn with `seed`; 0 =
        all). A step costs about the number of points, so this bounds the time of large
        problems. Every other point then gets, for each final cluster, the 3D point that
        best explains its track under that cluster's fitted motion (`assign_steps` Adam
        steps), and joins the cluster that explains it best, as the fitted points do.
    """

    steps_per_phase: Annotated[int, msgspec.Meta(ge=1, le=100_000)] = 500
    learning_rate: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.05
    clip_norm: Annotated[float, msgspec.Meta(gt=0.0)] = 1e-3
    warmup_steps: Annotated[int, msgspec.Meta(ge=1)] = 20
    low_visibility: Annotated[float, msgspec.Meta(ge=0.0, lt=1.0)] = 0.1
    focal_length: Annotated[float, msgspec.Meta(gt=0.0)] = 1.0
    fork_noise: Annotated[float, msgspec.Meta(ge=0.0)] = 1e-6
    loss_ema: Annotated[float, msgspec.Meta(ge=0.0, lt=1.0)] = 0.9
    train_centroids: bool = True
    loss_frames: Annotated[int, msgspec.Meta(ge=1)] = 1024
    refine_steps: Annotated[int, msgspec.Meta(ge=0)] = 0
    fit_first: bool = True
    depth_penalty: Literal["reference", "clamp"] = "clamp"
    point_fit: Annotated[float, msgspec.Meta(ge=0.0)] = 1.0
    restarts: Annotated[int, msgspec.Meta(ge=1, le=64)] = 1
    frame_stride: Annotated[int, msgspec.Meta(ge=1, le=64)] = 1
    max_points: Annotated[int, msgspec.Meta(ge=0)] = 0
    assign_steps: Annotated[int, msgspec.Meta(ge=1)] = 300
