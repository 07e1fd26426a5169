"""Fitting the clustering: recursive splitting with forks, then deletion of clusters.

Paper, Appendix "Clustering Implementation Details" ("Splitting and merging"); schedule and
objectives as in `shared/specs/clustering/SPEC.md` sections 7-11. Each phase of
`steps_per_phase` optimiser steps runs as one jitted `lax.scan`; the split / delete events
between phases are done on the host with numpy, on padded cluster slots, so a problem size
bucket (N, T, K slots) compiles once for all its phases.

Where we depart from the reference (each switchable in `ClusterParams` unless noted):
* `fit_first`, `point_fit`, `depth_penalty="clamp"`: fixes for dead clusters, for points that
  cannot move to a better cluster, and for depths stuck at the clamp (see the fields); with
  the reference's settings, synthetic 3-body scenes mostly ended at ARI 0.4-0.8.
* `restarts`, `frame_stride`, `max_points` (not in the reference): the best of several fits,
  frame subsampling, and fitting the network to a subset of the points and assigning the
  others to its motions; measured in docs/planning.md.
* The random out-of-range depth noise is replaced by its expected cost (`model.project`).
* Rotations are proper (det +1) rather than the reference's reflection (`model`).
* A phase's EMA of candidate losses starts from 0 as in the reference; the last deletion is
  not followed by an optimiser step (the reference makes one at a tiny rate).
"""

from __future__ import annotations

import functools
import math
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import msgspec
import numpy as np
import optax

from robotap.algorithms.clustering import model
from robotap.algorithms.clustering.params import ClusterParams

_BIG = 1e10  # stands for "not a candidate": finite, so no inf - inf in masked sums
_SPLIT, _DELETE, _FIT = 0, 1, 2  # objectives of a phase
# Z range outside which the depth penalty acts: the reference's, or the depth clamp's own.
_PENALTY_RANGES = {"reference": (0.5, 2.0), "clamp": (-0.5, 1.0)}


class FitState(NamedTuple):
    """The optimiser's state between phases (a pytree: it is the `lax.scan` carry).

    net: the networks' parameters; opt_state: Adam's; bn: batch-norm statistics; key: PRNG;
    step: global step count; since_event: steps since the last split / delete (warm-up)."""

    net: Any
    opt_state: Any
    bn: Any
    key: jax.Array
    step: jax.Array
    since_event: jax.Array


class ClusterMotions(msgspec.Struct, frozen=True):
    """The fitted clusters' motions, to assign points that were not clustered
    (`assign_to_clusters`).

    cos, sin: [T', K] float32, in-plane rotation per clustered frame and cluster;
    trans: [T', K, 3] float32; frame_index: [t] int, the input frames that were clustered
    (T' >= t, padded); num_frames: T of the input tracks; image_size: (H, W).
    """

    cos: np.ndarray
    sin: np.ndarray
    trans: np.ndarray
    frame_index: np.ndarray
    num_frames: int
    image_size: tuple[int, int]


class ClusterResult(msgspec.Struct, frozen=True):
    """Output of `cluster_tracks` for the N input points, in input order.

    labels: [N] int, cluster id in 0..num_clusters-1, or -1 for points not clustered
        (visible in too few frames).
    errors: [N] float, mean squared reprojection error per visible frame under the
        point's cluster, in (x/W, y/H) units (what "Avg Err Removal" thresholds); NaN for -1.
    sum_errors: [N, num_clusters] float, summed squared error under every cluster (NaN rows
        for -1); labels = argmin over the last axis.
    num_clusters: K_fin.
    final_loss: mean squared reprojection error per visible observation under each point's
        best final cluster (x/W, y/H units; of the restart kept, see `restarts`).
    motions: the kept restart's cluster motions (`assign_to_clusters`).
    """

    labels: np.ndarray
    errors: np.ndarray
    sum_errors: np.ndarray
    num_clusters: int
    final_loss: float
    motions: ClusterMotions | None = None


def _bucket_points(n: int) -> int:
    # Multiples of 256, not powers of 2: a step costs about N, and 1536 tracked points (the
    # sim configs) would pay for 2048. One problem compiles once whatever its bucket.
    return max(256, 256 * math.ceil(n / 256))


def _bucket_frames(t: int) -> int:
    return max(64, 64 * math.ceil(t / 64))


def _bucket_slots(k: int) -> int:
    return k  # every slot costs compute in every step; K_max is fixed per problem anyway


def _candidate_losses(
    errors: jax.Array, active: jax.Array, denom: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Per-candidate losses, each [K] (BIG for inactive slots).

    errors: [3, N, K] (base, fork1, fork2); active: [K] bool.
    split[c] = sum_i min(min_{k active, k != c} E_base[i,k], E_f1[i,c], E_f2[i,c]) / sum v
    delete[c] = sum_i min_{k active, k != c} E_base[i,k] / sum v
    """
    k = errors.shape[-1]
    base = jnp.where(active[None, :], errors[0], _BIG)
    others = jnp.min(base[:, None, :] + _BIG * jnp.eye(k)[None], axis=-1)  # [N, c]
    split = jnp.minimum(others, jnp.minimum(errors[1], errors[2])).sum(0) / denom
    delete = jnp.minimum(others, _BIG).sum(0) / denom
    return jnp.where(active, split, _BIG), jnp.where(active, delete, _BIG)


def _optimizer(learning_rate: float, clip_norm: float) -> optax.GradientTransformation:
    return optax.chain(
        optax.clip_by_global_norm(clip_norm), optax.adam(learning_rate, b1=0.9, b2=0.99)
    )


@functools.partial(
    jax.jit,
    static_argnames=("steps", "learning_rate", "clip_norm", "warmup", "ema_decay", "focal",
                     "train_centroids", "loss_frames", "penalty_range", "point_fit"),
)
def _run_phase(
    state: tuple,
    data: tuple,
    active: jax.Array,
    mode: jax.Array,
    keep_best: jax.Array,
    total_steps: jax.Array,
    *,
    steps: int,
    learning_rate: float,
    clip_norm: float,
    warmup: int,
    ema_decay: float,
    focal: float,
    train_centroids: bool,
    loss_frames: int,
    penalty_range: tuple[float, float],
    point_fit: float,
) -> tuple[FitState, jax.Array, jax.Array]:
    """`steps` optimiser steps of the split (mode 0), delete (1) or plain fit (2) objective.

    state: a `FitState`.
    data: (points [N,T,2], vis [N,T], encoding [N,384] or None, layout [E,L], point_mask [N],
           frame_mask [T]).
    keep_best: L, how many of the best deletions the delete loss averages.
    Returns (state, EMA of the candidate losses [K], losses [steps]).
    """
    points, vis, encoding, layout, point_mask, frame_mask = data
    opt = _optimizer(learning_rate, clip_norm)
    num_slots = active.shape[0]
    subsample = loss_frames < frame_mask.shape[0]

    def loss_fn(params, bn, key):
        enc = model.encode_points(params, points, vis) if train_centroids else encoding
        frames = None
        if subsample:
            # A random subset of the real frames: padded frames sort last.
            score = jax.random.uniform(key, frame_mask.shape) + (1.0 - frame_mask)
            frames = jnp.argsort(score)[:loss_frames]
        errors, new_bn = model.reprojection_errors(
            params, points, vis, enc, layout, point_mask, frame_mask, bn, focal, True,
            frames=frames, penalty_range=penalty_range, detached_base=point_fit > 0,
        )
        denom = jnp.maximum((vis if frames is None else vis[:, frames]).sum(), 1.0)
        split, delete = _candidate_losses(errors, active, denom)
        rank = jnp.arange(num_slots)
        best = jnp.sort(delete)
        delete_loss = jnp.sum(jnp.where(rank < keep_best, best, 0.0)) / keep_best
        fit_loss = jnp.min(jnp.where(active[None], errors[0], _BIG), axis=1).sum() / denom
        loss = jnp.select([mode == 0, mode == 1], [jnp.min(split), delete_loss], fit_loss)
        if point_fit > 0:
            # Every point's 3D hypothesis under every active cluster is fitted to that
            # cluster's motion (transforms detached), not only under the cluster it is
            # assigned to: otherwise a point's hypotheses for other clusters go stale and
            # it can never move to a better cluster after a split.
            loss = loss + point_fit * jnp.where(active[None], errors[3], 0.0).sum() / (
                denom * jnp.maximum(active.sum(), 1)
            )
        return loss, (jnp.where(mode == 0, split, delete), new_bn)

    def step(carry, _):
        (params, opt_state, bn, key, gstep, since), ema = carry  # a FitState
        key, sub = jax.random.split(key)
        (loss, (cand, bn)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, bn, sub)
        updates, opt_state = opt.update(grads, opt_state, params)
        decay = 0.5 ** (
            (gstep > 0.25 * total_steps).astype(jnp.float32)
            + (gstep > 0.5 * total_steps)
            + (gstep > 0.75 * total_steps)
        )
        mult = jnp.minimum(1.0, (since + 1.0) / warmup) * decay
        params = optax.apply_updates(params, jax.tree.map(lambda u: u * mult, updates))
        ema = ema_decay * ema + (1.0 - ema_decay) * cand
        return (FitState(params, opt_state, bn, key, gstep + 1, since + 1), ema), loss

    ema0 = jnp.zeros((num_slots,), jnp.float32)
    (state, ema), losses = jax.lax.scan(step, (state, ema0), None, length=steps)
    return state, ema, losses


@functools.partial(jax.jit, static_argnames=("focal", "train_centroids", "penalty_range"))
def _evaluate(
    params, bn, data, *, focal: float, train_centroids: bool,
    penalty_range: tuple[float, float],
) -> jax.Array:
    """Summed errors [N, K] under the base head with moving-average BN (SPEC 11)."""
    points, vis, encoding, layout, point_mask, frame_mask = data
    enc = model.encode_points(params, points, vis) if train_centroids else encoding
    errors, _ = model.reprojection_errors(
        params, points, vis, enc, layout, point_mask, frame_mask, bn, focal, False, heads=1,
        penalty_range=penalty_range,
    )
    return errors[0]


def _validate(tracks: np.ndarray, visible: np.ndarray, image_size: tuple[int, int]) -> None:
    if tracks.ndim != 3 or tracks.shape[-1] != 2:
        raise ValueError(f"tracks must be [N, T, 2] (x, y pixels); got shape {tracks.shape}")
    if visible.shape != tracks.shape[:2]:
        raise ValueError(
            f"visible must be [N, T] = {tracks.shape[:2]} to match tracks; got {visible.shape}"
        )
    if len(image_size) != 2 or min(image_size) <= 0:
        raise ValueError(f"image_size must be (H, W) > 0; got {image_size}")
    if not np.isfinite(tracks[visible]).all():
        raise ValueError("tracks has non-finite (x, y) where visible is True")


def cluster_tracks(
    tracks: np.ndarray,
    visible: np.ndarray,
    image_size: tuple[int, int],
    max_clusters: int,
    params: ClusterParams | None = None,
    seed: int = 0,
    *,
    final_clusters: int | None = None,
    episode_starts: np.ndarray | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    threads: int = 1,
) -> ClusterResult:
    """Rigid-motion segmentation of point tracks by reprojection error (paper Sec. "Clustering").

    tracks: [N, T, 2] float, pixels, (x, y), all demos joined along time.
    visible: [N, T] bool.
    image_size: (H, W) pixels of the tracked frames.
    max_clusters: K_max, the count reached by recursive splitting (>= 1).
    final_clusters: K_fin, the count left after deleting over-segmented clusters
        (default: K_max, i.e. no deletion); 1 <= K_fin <= K_max.
    episode_starts: [E] int, first frame of each demo (default: one episode); the temporal
        smoothing conv does not reach across demo boundaries.
    seed: drives initialisation, fork noise and the penalty noise (the same seed gives the
        same result on the same machine).
    progress: called after each phase with (phases done, phases in all, what just ran), over
        all restarts (a phase is `steps_per_phase` compiled steps: minutes for big problems).
    threads: restarts fitted at once, each in its own thread (one fit's small ops leave
        part of a second core idle: 0.85x the wall time with 2 on 2 cores, docs/planning.md;
        the restarts are independent, so the result does not depend on it).
    """
    params = params or ClusterParams()
    tracks = np.asarray(tracks, dtype=np.float32)
    visible = np.asarray(visible, dtype=bool)
    _validate(tracks, visible, image_size)
    k_max = int(max_clusters)
    k_fin = k_max if final_clusters is None else int(final_clusters)
    if not 1 <= k_fin <= k_max:
        raise ValueError(f"need 1 <= final_clusters <= max_clusters; got {k_fin}, {k_max}")
    n_in, t_all = visible.shape
    starts = np.array([0] if episode_starts is None else episode_starts, dtype=np.int64)
    if starts.size == 0 or starts[0] != 0 or np.any(np.diff(starts) <= 0) or starts[-1] >= t_all:
        raise ValueError(f"episode_starts must increase from 0 and stay below T={t_all}; got {starts}")
    # Frame subsampling within each episode (every episode keeps its first frame).
    ends = np.r_[starts[1:], t_all]
    frame_index = np.concatenate(
        [np.arange(a, b, params.frame_stride) for a, b in zip(starts, ends, strict=True)]
    )
    lengths = np.array([len(range(a, b, params.frame_stride)) for a, b in zip(starts, ends, strict=True)])
    starts = np.r_[0, np.cumsum(lengths)[:-1]]
    tracks, visible = tracks[:, frame_index], visible[:, frame_index]
    t_in = frame_index.size

    keep = visible.mean(1) > params.low_visibility
    kept = np.flatnonzero(keep)
    if kept.size == 0:
        raise ValueError(
            f"no point is visible in more than {params.low_visibility:.0%} of the {t_in} frames"
        )
    height, width = image_size
    # The network is fitted to at most `max_points` of the kept points; the others are
    # assigned afterwards by fitting their 3D points to the clusters' motions.
    order = kept
    num_fit = kept.size
    if 0 < params.max_points < kept.size:
        pick = np.random.default_rng(seed).permutation(kept.size)
        order = np.r_[np.sort(kept[pick[: params.max_points]]), np.sort(kept[pick[params.max_points :]])]
        num_fit = params.max_points
    n, t = _bucket_points(num_fit), _bucket_frames(t_in)

    normalised = np.zeros((kept.size, t, 2), np.float32)
    normalised[:, :t_in] = tracks[order] / np.array([width, height], np.float32)
    seen = np.zeros((kept.size, t), np.float32)
    seen[:, :t_in] = visible[order]
    normalised *= seen[..., None]  # positions where invisible never matter
    points = np.zeros((n, t, 2), np.float32)
    vis = np.zeros((n, t), np.float32)
    points[:num_fit], vis[:num_fit] = normalised[:num_fit], seen[:num_fit]
    layout = np.full((starts.size, _bucket_frames(int(lengths.max()))), -1, np.int32)
    for row, (a, length) in enumerate(zip(starts, lengths, strict=True)):
        layout[row, :length] = np.arange(a, a + length)
    point_mask = (np.arange(n) < num_fit).astype(np.float32)
    frame_mask = (np.arange(t) < t_in).astype(np.float32)
    padded = (points, vis, layout, point_mask, frame_mask)

    phases = (2 * k_max - k_fin - 1) + int(params.fit_first) + int(bool(params.refine_steps or k_max == 1))
    lock = threading.Lock()
    finished = [0]  # phases done over all restarts

    def fit_restart(r: int) -> tuple[float, np.ndarray, tuple]:
        def on_phase(done: int, label: str) -> None:
            if progress is not None:
                with lock:
                    finished[0] += 1
                    progress(finished[0], params.restarts * phases,
                             f"restart {r + 1}/{params.restarts}: {label}")

        errors_all, motions = _fit_once(padded, num_fit, k_max, k_fin, params, seed + r,
                                        on_phase)
        if num_fit < kept.size:
            rest = _fit_points_to_motions(
                jnp.asarray(normalised[num_fit:]), jnp.asarray(seen[num_fit:]), *motions,
                steps=params.assign_steps, focal=params.focal_length,
                penalty_range=_PENALTY_RANGES[params.depth_penalty],
            )
            errors_all = np.concatenate([errors_all, np.asarray(rest)])
        # Mean squared error per visible observation under the points' best clusters.
        return float(errors_all.min(axis=1).sum() / max(seen.sum(), 1.0)), errors_all, motions

    workers = max(1, min(int(threads), params.restarts))
    if workers == 1:
        fits = [fit_restart(r) for r in range(params.restarts)]
    else:
        with ThreadPoolExecutor(workers, thread_name_prefix="cluster-restart") as pool:
            fits = list(pool.map(fit_restart, range(params.restarts)))
    # The first restart of the lowest error, as when they ran one after another.
    best = min(fits, key=lambda fit: fit[0])
    fit_error, errors_all, motions = best
    labels_kept = np.argmin(errors_all, axis=1)
    counts = np.maximum(visible[order].sum(1), 1)
    labels = np.full(n_in, -1, np.int64)
    labels[order] = labels_kept
    errors = np.full(n_in, np.nan)
    errors[order] = errors_all[np.arange(kept.size), labels_kept] / counts
    sum_errors = np.full((n_in, k_fin), np.nan)
    sum_errors[order] = errors_all
    return ClusterResult(
        labels=labels, errors=errors, sum_errors=sum_errors, num_clusters=k_fin,
        final_loss=fit_error,
        motions=None if motions is None else ClusterMotions(
            cos=np.asarray(motions[0]), sin=np.asarray(motions[1]), trans=np.asarray(motions[2]),
            frame_index=frame_index, num_frames=t_all, image_size=(int(height), int(width))),
    )


def assign_to_clusters(
    motions: ClusterMotions,
    tracks: np.ndarray,
    visible: np.ndarray,
    params: ClusterParams | None = None,
) -> ClusterResult:
    """Labels and errors of points that were not clustered, under clusters already fitted:
    each point joins the cluster whose motion best explains its track with its own best 3D
    point (as `cluster_tracks` does for the points beyond `max_points`). For points added
    after a clustering (the plan builder's extra queries), without fitting again.

    tracks: [M, T, 2] pixels (x, y) over the same T frames as the clustered tracks;
    visible: [M, T] bool; params: the clustering's (`assign_steps`, `focal_length`,
    `depth_penalty`, `low_visibility`). Returns a `ClusterResult` for the M points
    (`motions` None, `final_loss` over the assigned points).
    """
    params = params or ClusterParams()
    tracks = np.asarray(tracks, dtype=np.float32)
    visible = np.asarray(visible, dtype=bool)
    _validate(tracks, visible, motions.image_size)
    if tracks.shape[1] != motions.num_frames:
        raise ValueError(f"tracks have {tracks.shape[1]} frames, the clusters were fitted on "
                         f"{motions.num_frames}")
    m = tracks.shape[0]
    k = motions.cos.shape[1]
    t_pad = motions.cos.shape[0]
    tracks, visible = tracks[:, motions.frame_index], visible[:, motions.frame_index]
    kept = np.flatnonzero(visible.mean(1) > params.low_visibility)
    height, width = motions.image_size
    labels = np.full(m, -1, np.int64)
    errors = np.full(m, np.nan)
    sum_errors = np.full((m, k), np.nan)
    if kept.size == 0:
        return ClusterResult(labels, errors, sum_errors, k, float("nan"))
    seen = np.zeros((kept.size, t_pad), np.float32)
    seen[:, : visible.shape[1]] = visible[kept]
    points = np.zeros((kept.size, t_pad, 2), np.float32)
    points[:, : visible.shape[1]] = tracks[kept] / np.array([width, height], np.float32)
    points *= seen[..., None]
    # Padded to the point buckets so that repeated calls share one compiled program.
    n = _bucket_points(kept.size)
    padded_points = np.zeros((n, t_pad, 2), np.float32)
    padded_seen = np.zeros((n, t_pad), np.float32)
    padded_points[: kept.size], padded_seen[: kept.size] = points, seen
    errors_all = np.asarray(_fit_points_to_motions(
        jnp.asarray(padded_points), jnp.asarray(padded_seen), jnp.asarray(motions.cos),
        jnp.asarray(motions.sin), jnp.asarray(motions.trans), steps=params.assign_steps,
        focal=params.focal_length, penalty_range=_PENALTY_RANGES[params.depth_penalty],
    ))[: kept.size]
    best = np.argmin(errors_all, axis=1)
    labels[kept] = best
    errors[kept] = errors_all[np.arange(kept.size), best] / np.maximum(seen.sum(1), 1)
    sum_errors[kept] = errors_all
    loss = float(errors_all.min(axis=1).sum() / max(seen.sum(), 1.0))
    return ClusterResult(labels, errors, sum_errors, k, loss)


def _fit_once(
    padded: tuple, num_kept: int, k_max: int, k_fin: int, params: ClusterParams, seed: int,
    on_phase: Callable[[int, str], None] = lambda done, label: None,
) -> tuple[np.ndarray, tuple[jax.Array, jax.Array, jax.Array]]:
    """One fit from `seed`: split to k_max, delete to k_fin.

    padded: (points [N, T, 2], vis [N, T], layout [E, L], point_mask [N], frame_mask [T]).
    Returns the summed errors [num_kept, k_fin] and the final clusters' motions
    (cos, sin [T, k_fin], translation [T, k_fin, 3]; see `model.in_plane_transforms`).
    """
    points, vis, layout, point_mask, frame_mask = padded
    slots = _bucket_slots(k_max)
    rng = np.random.default_rng(seed)
    centroid_index = rng.integers(0, num_kept, size=model.NUM_CENTROIDS)
    key = jax.random.PRNGKey(seed)
    key, init_key = jax.random.split(key)
    net = model.init_params(init_key, points, vis, centroid_index, slots)
    encoding = None
    if not params.train_centroids:
        encoding = _encode(net, jnp.asarray(points), jnp.asarray(vis))
    data = (
        jnp.asarray(points), jnp.asarray(vis), encoding, jnp.asarray(layout),
        jnp.asarray(point_mask), jnp.asarray(frame_mask),
    )
    opt = _optimizer(params.learning_rate, params.clip_norm)
    bn = model.init_bn_stats()
    # Before the first event the warm-up counter starts high: no warm-up (SPEC 10).
    state = FitState(net, opt.init(net), bn, key, jnp.int32(0), jnp.float32(1000.0))
    active = np.zeros(slots, bool)
    active[0] = True
    penalty = _PENALTY_RANGES[params.depth_penalty]
    phases = (2 * k_max - k_fin - 1) + int(params.fit_first)
    total = params.steps_per_phase * phases
    static = dict(
        steps=params.steps_per_phase, learning_rate=params.learning_rate,
        clip_norm=params.clip_norm, warmup=params.warmup_steps, ema_decay=params.loss_ema,
        focal=params.focal_length, train_centroids=params.train_centroids,
        loss_frames=params.loss_frames, penalty_range=penalty, point_fit=params.point_fit,
    )

    def heads_to_numpy(p):
        return np.array(p["point_head"]), np.array(p["transform_head"])

    def remake_forks(net, point_head, transform_head):
        for head in (point_head, transform_head):
            for fork in (1, 2):
                head[fork] = head[0] + params.fork_noise * rng.standard_normal(head[0].shape)
        return net | {"point_head": jnp.asarray(point_head),
                      "transform_head": jnp.asarray(transform_head)}

    done = 0
    if params.fit_first:
        state, _, _ = _run_phase(
            state, data, jnp.asarray(active), jnp.int32(_FIT), jnp.float32(1.0),
            jnp.float32(max(total, 1)), **static,
        )
        net = remake_forks(dict(state.net), *heads_to_numpy(state.net))
        state = state._replace(net=net, opt_state=opt.init(net), since_event=jnp.float32(0.0))
        done += 1
        on_phase(done, "first fit, 1 cluster")

    for _ in range(k_max - 1):  # split phases: K -> K + 1 at the end of each
        state, ema, _ = _run_phase(
            state, data, jnp.asarray(active), jnp.int32(_SPLIT), jnp.float32(1.0),
            jnp.float32(max(total, 1)), **static,
        )
        ema = np.where(active, np.asarray(ema), np.inf)
        j = int(np.argmin(ema))
        new = int(np.flatnonzero(~active)[0])
        net = dict(state.net)
        point_head, transform_head = heads_to_numpy(net)
        point_head[0][:, j] = point_head[1][:, j]
        point_head[0][:, new] = point_head[2][:, j]
        transform_head[0][:, j] = transform_head[1][:, j]
        transform_head[0][:, new] = transform_head[2][:, j]
        net = remake_forks(net, point_head, transform_head)
        active[new] = True
        # Adam restarts after a split; the BN statistics and the step count carry on.
        state = state._replace(net=net, opt_state=opt.init(net), since_event=jnp.float32(0.0))
        done += 1
        on_phase(done, f"split to {int(active.sum())} clusters")

    while active.sum() > k_fin:  # delete phases: K -> K - 1 at the end of each
        k = int(active.sum())
        keep_best = min(k, k - k_fin + 3)
        state, ema, _ = _run_phase(
            state, data, jnp.asarray(active), jnp.int32(_DELETE), jnp.float32(keep_best),
            jnp.float32(max(total, 1)), **static,
        )
        ema = np.where(active, np.asarray(ema), np.inf)
        active[int(np.argmin(ema))] = False
        # Adam keeps its moments after a deletion (the deleted slot's are simply unused).
        state = state._replace(since_event=jnp.float32(0.0))
        done += 1
        on_phase(done, f"deleted to {int(active.sum())} clusters")

    if params.refine_steps or k_max == 1:
        # Plain fit of the final clusters (not in the reference, whose last deletion lands on
        # its last step): lets the survivors absorb the deleted clusters' points.
        state = state._replace(opt_state=opt.init(state.net), since_event=jnp.float32(0.0))
        # In scans of the phases' own length where it divides the refit (the planner's 300
        # = 3 x 100): the same steps one after another, without compiling a second program
        # (~7 s on this CPU); a remainder runs as one scan of its own length.
        for steps in _chunks(params.refine_steps or params.steps_per_phase,
                             params.steps_per_phase):
            state, _, _ = _run_phase(
                state, data, jnp.asarray(active), jnp.int32(_FIT), jnp.float32(1.0),
                jnp.float32(max(total, 1)), **(static | {"steps": steps}),
            )
        done += 1
        on_phase(done, "refit of the final clusters")

    errors_all = np.asarray(
        _evaluate(
            state.net, state.bn, data, focal=params.focal_length,
            train_centroids=params.train_centroids, penalty_range=penalty,
        )
    )[:num_kept][:, active]
    cos, sin, trans = _motions(state.net, state.bn, data[3], data[5])
    keep = jnp.asarray(np.flatnonzero(active))
    return errors_all, (cos[:, keep], sin[:, keep], trans[:, keep])


def _chunks(steps: int, size: int) -> list[int]:
    """`steps` as whole runs of `size` and one shorter remainder (if any), in that order."""
    return [size] * (steps // size) + ([steps % size] if steps % size else [])


_encode = jax.jit(model.encode_points)


@jax.jit
def _motions(params, bn, layout, frame_mask) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Every slot's per-frame transform under the base head, with moving-average BN:
    cos, sin [T, K], translation [T, K, 3]."""
    u, _ = model.frame_features(params, layout, frame_mask, bn, False)
    return model.in_plane_transforms(jnp.einsum("tf,fkj->tkj", u, params["transform_head"][0]))


@functools.partial(jax.jit, static_argnames=("steps", "focal", "penalty_range"))
def _fit_points_to_motions(
    points: jax.Array, vis: jax.Array, cos: jax.Array, sin: jax.Array, trans: jax.Array, *,
    steps: int, focal: float, penalty_range: tuple[float, float],
) -> jax.Array:
    """Summed squared errors [M, K] of tracks under fixed cluster motions, each (point,
    cluster) with its best 3D point: a free 3D point per pair, fitted by Adam.

    points: [M, T, 2] in [0, 1] units (0 where invisible); vis: [M, T] 0/1;
    cos, sin: [T, K]; trans: [T, K, 3] (`_motions`). The fitted network's own points come
    from its point head instead; this stands in for it for points it was not fitted to.
    """
    m, k = points.shape[0], cos.shape[1]

    def errors(p3):
        x, y, oob = model.project(p3, cos, sin, trans, focal, penalty_range)
        sq = (points[:, :, None, 0] - x) ** 2 + (points[:, :, None, 1] - y) ** 2
        return ((sq + model.OOB_PENALTY * oob * oob) * vis[..., None]).sum(1)

    opt = optax.adam(optax.cosine_decay_schedule(0.05, steps))
    p3 = jnp.zeros((m, k, 3), jnp.float32)

    def step(carry, _):
        p3, opt_state = carry
        grads = jax.grad(lambda p: errors(p).sum())(p3)
        updates, opt_state = opt.update(grads, opt_state, p3)
        return (optax.apply_updates(p3, updates), opt_state), None

    (p3, _), _ = jax.lax.scan(step, (p3, opt.init(p3)), None, length=steps)
    return errors(p3)
