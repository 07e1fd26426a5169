"""The clustering network: 3D point hypotheses P[i, k] and per-frame rigid transforms A[t, k].

Paper, Appendix "Clustering Implementation Details"; layer sizes and initialisation follow
the official `tapir_clustering.py` as described in `shared/specs/clustering/SPEC.md` (section
numbers below refer to it). Everything is padded: N points to a bucket with `point_mask`,
T frames to a bucket with `frame_mask`, clusters to `K` slots of which `active` are in use,
so that one compiled program serves every split and deletion of one problem size.

Conventions: coordinates are x/W, y/H in [0, 1] (origin top-left); heads carry a leading
axis of 3: `base`, `fork1`, `fork2` (SPEC section 8).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

Params = dict[str, Any]
BNStats = dict[str, Any]

NUM_CENTROIDS = 384
POINT_FEATURES = 64
POINT_BOTTLENECK = 32
FRAME_FEATURES = 64
FRAME_HIDDEN = 128
FRAME_BOTTLENECK = 64
CONV_TAPS = 128
BN_DECAY = 0.99
BN_EPS = 1e-5
HEADS = 3  # base, fork1, fork2

# BatchNorm layers: name -> (width, which batch axis: "points" or "frames").
BN_LAYERS = {
    "bn_conv": (FRAME_FEATURES, "frames"),
    "bn_point_in": (POINT_FEATURES, "points"),
    "bn_point_res0": (POINT_BOTTLENECK, "points"),
    "bn_point_res1": (POINT_BOTTLENECK, "points"),
    "bn_frame_res0": (FRAME_BOTTLENECK, "frames"),
    "bn_frame_res1": (FRAME_BOTTLENECK, "frames"),
}


def _trunc_normal(key: jax.Array, shape: tuple[int, ...], std: float) -> jax.Array:
    """Normal truncated at +-2 std (Haiku's TruncatedNormal)."""
    return jax.random.truncated_normal(key, -2.0, 2.0, shape, jnp.float32) * std


def _linear(key: jax.Array, fan_in: int, fan_out: int) -> dict[str, jax.Array]:
    return {
        "w": _trunc_normal(key, (fan_in, fan_out), 1.0 / np.sqrt(fan_in)),
        "b": jnp.zeros((fan_out,), jnp.float32),
    }


def init_params(
    key: jax.Array,
    points: np.ndarray,
    vis: np.ndarray,
    centroid_index: np.ndarray,
    num_slots: int,
) -> Params:
    """Initial parameters for padded data.

    points: [N, T, 2] float32 in [0, 1] (padded); vis: [N, T] float32 0/1 (padded with 0).
    centroid_index: [384] int, track indices drawn with replacement (SPEC 2).
    num_slots: K, cluster slots (the largest cluster count, rounded up to a bucket).
    """
    n, t = vis.shape
    keys = iter(jax.random.split(key, 32))
    masked = points * vis[..., None]
    params: Params = {
        # [C, T, 2] and [C, T]; the weight used is |raw| / 100 (SPEC 2).
        "centroid_pos": jnp.asarray(masked[centroid_index]),
        "centroid_tw_raw": jnp.asarray(100.0 * vis[centroid_index]),
        "point_state": jnp.zeros((n, POINT_FEATURES), jnp.float32),
        "enc_in": _linear(next(keys), NUM_CENTROIDS, POINT_FEATURES),
        "point_lin": _linear(next(keys), POINT_FEATURES, POINT_FEATURES),
        "point_res": [
            {
                "down": _linear(next(keys), POINT_FEATURES, POINT_BOTTLENECK),
                "up": _linear(next(keys), POINT_BOTTLENECK, POINT_FEATURES),
            }
            for _ in range(2)
        ],
        "frame_state": _trunc_normal(next(keys), (t, FRAME_FEATURES), 1.0),
        "conv": {
            "w": _trunc_normal(next(keys), (CONV_TAPS, FRAME_FEATURES), 1.0 / np.sqrt(CONV_TAPS)),
            "b": jnp.zeros((FRAME_FEATURES,), jnp.float32),
        },
        "frame_lin": _linear(next(keys), FRAME_FEATURES, FRAME_HIDDEN),
        "frame_res": [
            {
                "down": _linear(next(keys), FRAME_HIDDEN, FRAME_BOTTLENECK),
                "up": _linear(next(keys), FRAME_BOTTLENECK, FRAME_HIDDEN),
            }
            for _ in range(2)
        ],
        "bn": {
            name: {"scale": jnp.ones((w,), jnp.float32), "offset": jnp.zeros((w,), jnp.float32)}
            for name, (w, _) in BN_LAYERS.items()
        },
    }
    # Point head: one 64x3 matrix per (point, cluster); forks start as base + 1e-4 noise.
    base = _trunc_normal(next(keys), (n, num_slots, POINT_FEATURES, 3), 1.0)
    forks = [base + 1e-4 * _trunc_normal(next(keys), base.shape, 1.0) for _ in range(2)]
    params["point_head"] = jnp.stack([base, *forks])  # [3, N, K, 64, 3]
    # Transform head: the three heads are drawn independently (SPEC 4).
    base = _trunc_normal(next(keys), (FRAME_HIDDEN, num_slots, 12), 1.0)
    forks = [_trunc_normal(next(keys), base.shape, 1.0) for _ in range(2)]
    params["transform_head"] = jnp.stack([base, *forks])  # [3, 128, K, 12]
    return params


def init_bn_stats() -> BNStats:
    """Zero-debiased moving averages (Haiku EMA): hidden values and a step counter."""
    return {
        name: {
            "mean": jnp.zeros((w,), jnp.float32),
            "var": jnp.zeros((w,), jnp.float32),
        }
        for name, (w, _) in BN_LAYERS.items()
    } | {"count": jnp.zeros((), jnp.float32)}


def _batch_norm(
    x: jax.Array,
    mask: jax.Array,
    affine: dict[str, jax.Array],
    stats: dict[str, jax.Array],
    count: jax.Array,
    training: bool,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """BatchNorm over the leading axis, counting only rows where `mask` [B] is 1."""
    if training:
        weight = mask[:, None] / jnp.maximum(mask.sum(), 1.0)
        mean = (x * weight).sum(0)
        var = jnp.maximum((x * x * weight).sum(0) - mean * mean, 0.0)
        new_stats = {
            "mean": BN_DECAY * stats["mean"] + (1 - BN_DECAY) * mean,
            "var": BN_DECAY * stats["var"] + (1 - BN_DECAY) * var,
        }
    else:
        debias = 1.0 - BN_DECAY ** jnp.maximum(count, 1.0)
        mean, var = stats["mean"] / debias, stats["var"] / debias
        new_stats = stats
    y = (x - mean) * jax.lax.rsqrt(var + BN_EPS) * affine["scale"] + affine["offset"]
    return y, new_stats


def _dense(layer: dict[str, jax.Array], x: jax.Array) -> jax.Array:
    return x @ layer["w"] + layer["b"]


def encode_points(params: Params, points: jax.Array, vis: jax.Array) -> jax.Array:
    """Soft assignment of each track to the centroid bank, e [N, 384] (SPEC 2).

    D[i, j] = sum_t v[i,t] (w[t,j]^2 (|p|^2 + |c|^2) - 2 w[t,j] <p, c>); e = L1-normalised
    exp(-10 D).
    """
    c = params["centroid_pos"]  # [C, T, 2]
    w = jnp.abs(params["centroid_tw_raw"]) / 100.0  # [C, T]
    masked = points * vis[..., None]
    sq = (masked * masked).sum(-1)  # [N, T]: v |p|^2 for binary v
    dist = (
        sq @ (w * w).T
        + vis @ (w * w * (c * c).sum(-1)).T
        - 2.0 * masked.reshape(masked.shape[0], -1) @ (c * w[..., None]).reshape(c.shape[0], -1).T
    )
    kernel = jnp.exp(-10.0 * dist)
    return kernel / jnp.maximum(kernel.sum(-1, keepdims=True), 1e-8)


def point_features(
    params: Params, encoding: jax.Array, point_mask: jax.Array, bn: BNStats, training: bool
) -> tuple[jax.Array, BNStats]:
    """Point MLP (SPEC 2): encoding [N, 384] -> features s [N, 64]."""
    new_bn = dict(bn)
    h = params["point_state"] + _dense(params["enc_in"], encoding)
    h, new_bn["bn_point_in"] = _batch_norm(
        h, point_mask, params["bn"]["bn_point_in"], bn["bn_point_in"], bn["count"], training
    )
    s = jax.nn.relu(_dense(params["point_lin"], h))
    for j, block in enumerate(params["point_res"]):
        name = f"bn_point_res{j}"
        z, new_bn[name] = _batch_norm(
            _dense(block["down"], s), point_mask, params["bn"][name], bn[name], bn["count"],
            training,
        )
        s = s + _dense(block["up"], jax.nn.relu(z))
    return s, new_bn


def _episode_conv(params: Params, frame_state: jax.Array, layout: jax.Array) -> jax.Array:
    """Depthwise 128-tap conv, zero 'SAME' padding, never across episode boundaries (SPEC 3).

    frame_state: [T, 64]. layout: [E, L] int, the frame index at each position of each
    episode laid out in its own row (-1 past its end), L >= the longest episode.
    out[t] = b + sum_m w[m] * in[t - 63 + m] over frames of t's episode (a cross-correlation).
    Rows are convolved as a batch, so each episode sees zeros beyond its ends.
    """
    rows = jnp.where(layout[..., None] >= 0, frame_state[jnp.maximum(layout, 0)], 0.0)
    length = rows.shape[1]
    # As a linear convolution with the reversed filter, computed by FFT (its gradient is FFTs
    # too): on CPU this is ~10x faster than XLA's grouped convolution or 128 shifted adds.
    # y = (w reversed) * x, and out[t] = y[t + 64].
    size = length + CONV_TAPS
    spectrum = jnp.fft.rfft(rows, n=size, axis=1) * jnp.fft.rfft(
        params["conv"]["w"][::-1], n=size, axis=0
    )
    out = jnp.fft.irfft(spectrum, n=size, axis=1)[:, CONV_TAPS // 2 : CONV_TAPS // 2 + length]
    flat = out.reshape(-1, FRAME_FEATURES)
    position = jnp.zeros((frame_state.shape[0],), jnp.int32).at[
        jnp.where(layout >= 0, layout, frame_state.shape[0])
    ].set(jnp.arange(layout.size, dtype=jnp.int32).reshape(layout.shape), mode="drop")
    return flat[position] + params["conv"]["b"]


def frame_features(
    params: Params, layout: jax.Array, frame_mask: jax.Array, bn: BNStats, training: bool
) -> tuple[jax.Array, BNStats]:
    """Smooth temporal latent (SPEC 3): frame_state [T, 64] -> u [T, 128].

    layout: [E, L] episode layout of the frames (see `_episode_conv`).
    """
    new_bn = dict(bn)
    u = _episode_conv(params, params["frame_state"], layout)
    u, new_bn["bn_conv"] = _batch_norm(
        u, frame_mask, params["bn"]["bn_conv"], bn["bn_conv"], bn["count"], training
    )
    u = jax.nn.relu(_dense(params["frame_lin"], u))
    for j, block in enumerate(params["frame_res"]):
        name = f"bn_frame_res{j}"
        z, new_bn[name] = _batch_norm(
            jax.nn.relu(_dense(block["down"], u)), frame_mask, params["bn"][name], bn[name],
            bn["count"], training,
        )
        u = u + _dense(block["up"], z)
    return 0.01 * u, new_bn


@jax.custom_vjp
def _clip_gradient(x: jax.Array) -> jax.Array:
    return x


def _clip_gradient_fwd(x: jax.Array) -> tuple[jax.Array, None]:
    return x, None


def _clip_gradient_bwd(_: None, g: jax.Array) -> tuple[jax.Array]:
    return (jnp.clip(g, -100.0, 100.0),)


_clip_gradient.defvjp(_clip_gradient_fwd, _clip_gradient_bwd)


def in_plane_transforms(raw: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """In-plane-rotation transforms from the head's 12 numbers per (frame, cluster) (SPEC 4).

    raw: [..., 12] (a row-major 3x4 matrix m). Returns (cos, sin, translation [..., 3]) of
    A = [[a, -b, 0 | tx], [b, a, 0 | ty], [0, 0, 1 | tz]] with (a, b) = unit(m[1,0], m[1,1]).
    This is a proper rotation; the reference builds the reflection [[-b, a], [a, b]] instead,
    which the free 3D points absorb (SPEC 4), so the fit is the same.
    """
    m = _clip_gradient(raw)
    a, b = m[..., 4], m[..., 5]
    inv = jax.lax.rsqrt(jnp.maximum(a * a + b * b, 1e-12))
    return a * inv, b * inv, jnp.stack([m[..., 3], m[..., 7], m[..., 11]], -1)


def project(
    points3d: jax.Array,
    cos: jax.Array,
    sin: jax.Array,
    trans: jax.Array,
    focal: float,
    penalty_range: tuple[float, float] = (0.5, 2.0),
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Reprojection R(A_{t,k} P_{i,k}) (SPEC 5) for every point, frame and cluster.

    points3d: [N, K, 3]; cos, sin: [T, K]; trans: [T, K, 3].
    Returns predicted x, y and the out-of-range amount of Z, each [N, T, K], [0, 1] units.
    depth = clip(Z + 1, 0.5, 2); oob = distance of Z outside `penalty_range`. The reference's
    range, (0.5, 2), is not the clamp's (Z in [-0.5, 1]): Z then settles at the upper clamp,
    where depth has no gradient and a cluster cannot express a change of scale (SPEC 12).
    """
    px, py, pz = points3d[:, None, :, 0], points3d[:, None, :, 1], points3d[:, None, :, 2]
    x = cos * px - sin * py + trans[..., 0]
    y = sin * px + cos * py + trans[..., 1]
    z = pz + trans[..., 2]
    depth = jnp.clip(z + 1.0, 0.5, 2.0)
    oob = jax.nn.relu(z - penalty_range[1]) + jax.nn.relu(penalty_range[0] - z)
    return focal * x / depth, focal * y / depth, oob


# The reference adds 0.1 * eps * oob (eps ~ N(0, 1), the same for x and y) to the prediction.
# Its expected squared-error cost is 2 * 0.01 * oob^2; we add that instead of sampling, which
# has the same expected gradient and spares drawing N*T*K normals per step (the slowest part
# of a CPU step).
OOB_PENALTY = 2 * 0.1**2


def reprojection_errors(
    params: Params,
    points: jax.Array,
    vis: jax.Array,
    encoding: jax.Array,
    layout: jax.Array,
    point_mask: jax.Array,
    frame_mask: jax.Array,
    bn: BNStats,
    focal: float,
    training: bool,
    heads: int = HEADS,
    frames: jax.Array | None = None,
    penalty_range: tuple[float, float] = (0.5, 2.0),
    detached_base: bool = False,
) -> tuple[jax.Array, BNStats]:
    """E[h, i, k] = sum_t v[i,t] ||p[i,t] - R(A_{t,k} P_{i,k})||^2 for the first `heads` heads.

    points: [N, T, 2]; vis: [N, T]; encoding: [N, 384]; layout: [E, L] episode layout.
    frames: [F] int, the frames the sum runs over (default all); the networks and the BN
        statistics always see all points and frames (SPEC 7, minibatch).
    penalty_range: the range of Z outside which the depth penalty acts (see `project`).
    detached_base: also return the base head's errors with the transforms' gradient
        stopped, as a last entry (so a loss on it fits only the 3D points).
    Returns ([heads (+1), N, K], new BN stats).
    """
    s, bn = point_features(params, encoding, point_mask, bn, training)
    u, bn = frame_features(params, layout, frame_mask, bn, training)
    if training:
        bn = bn | {"count": bn["count"] + 1.0}
    if frames is not None:
        u, points, vis = u[frames], points[:, frames], vis[:, frames]
    errors = []
    for h in [*range(heads), *([0] if detached_base else [])]:
        # Broadcast-and-sum rather than einsum: XLA CPU runs these per-point products (and
        # their gradients) as thousands of tiny matmuls otherwise.
        p3 = 0.01 * (s[:, None, :, None] * params["point_head"][h]).sum(2)
        raw = jnp.einsum("tf,fkj->tkj", u, params["transform_head"][h])
        if len(errors) == heads:  # the detached copy of the base head
            raw = jax.lax.stop_gradient(raw)
        cos, sin, trans = in_plane_transforms(raw)
        x, y, oob = project(p3, cos, sin, trans, focal, penalty_range)
        sq = (points[:, :, None, 0] - x) ** 2 + (points[:, :, None, 1] - y) ** 2
        sq = sq + OOB_PENALTY * oob * oob
        errors.append((sq * vis[..., None]).sum(1))
    return jnp.stack(errors), bn
