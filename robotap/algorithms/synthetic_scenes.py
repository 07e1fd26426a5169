"""Generated rigid scenes with known answers, for testing and benchmarking the plan builder.

A scene is K rigid bodies seen by a moving pinhole camera: body 0 is the static world (it
moves in the image only because the camera moves), bodies 1..K-1 translate and rotate in 3D
along smooth random paths. Points are sampled on the bodies, projected, jittered with pixel
noise and hidden by occlusion intervals and by leaving the image. The truth (which body each
point is on) comes with the tracks, so clustering can be scored by adjusted Rand index.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RigidScene:
    """Tracks of a generated scene.

    tracks:  [N, T, 2] float32, pixels, (x, y); where invisible, the (noisy) projection anyway.
    visible: [N, T] bool.
    labels:  [N] int, the body each point lies on (0 = static world).
    image_size: (H, W) pixels.
    """

    tracks: np.ndarray
    visible: np.ndarray
    labels: np.ndarray
    image_size: tuple[int, int]


def _rotation(axis_angle: np.ndarray) -> np.ndarray:
    """[..., 3] axis-angle -> [..., 3, 3] rotation matrices (Rodrigues)."""
    angle = np.linalg.norm(axis_angle, axis=-1, keepdims=True)
    axis = axis_angle / np.maximum(angle, 1e-12)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    skew = np.stack(
        [np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)],
        -2,
    )
    a = angle[..., None]
    eye = np.broadcast_to(np.eye(3), skew.shape)
    return eye + np.sin(a) * skew + (1 - np.cos(a)) * (skew @ skew)


def _smooth_path(rng: np.random.Generator, num_frames: int, dims: int, scale: float) -> np.ndarray:
    """[T, dims] smooth random path starting at 0: a sum of a few low-frequency sines."""
    s = np.linspace(0.0, 1.0, num_frames)[:, None]
    path = np.zeros((num_frames, dims))
    for harmonic in (1, 2, 3):
        amp = rng.normal(0, scale / harmonic, size=(1, dims))
        phase = rng.uniform(0, 2 * np.pi, size=(1, dims))
        path += amp * (np.sin(np.pi * harmonic * s + phase) - np.sin(phase))
    return path


def make_rigid_scene(
    num_bodies: int,
    num_points: int,
    num_frames: int,
    seed: int,
    *,
    image_size: tuple[int, int] = (256, 256),
    pixel_noise: float = 0.5,
    occlusion_fraction: float = 0.3,
    object_motion: float = 0.15,
    camera_motion: float = 0.1,
    out_of_plane: float = 0.2,
) -> RigidScene:
    """A scene of `num_bodies` rigid bodies (body 0 = static world) under a moving camera.

    num_points: N, split evenly between the bodies; num_frames: T.
    pixel_noise: std of the Gaussian added to every projected coordinate, pixels.
    occlusion_fraction: fraction of points that get one occlusion interval (10-40 % of T).
    object_motion: scale of the bodies' translations (m) and rotations (rad).
    camera_motion: scale of the camera's translation (m) and rotation (rad / 3).
    out_of_plane: scale of the tilt rotations relative to rotations about the optical axis
        (tabletop objects mostly slide and turn about the table normal; 1 = isotropic).
    """
    if num_bodies < 1 or num_points < num_bodies or num_frames < 2:
        raise ValueError(
            f"need num_bodies >= 1, num_points >= num_bodies, num_frames >= 2; got "
            f"{num_bodies}, {num_points}, {num_frames}"
        )
    rng = np.random.default_rng(seed)
    height, width = image_size
    focal = 0.9 * max(height, width)
    labels = np.sort(np.arange(num_points) % num_bodies)

    # Body-frame points. The world: a textured table plane at depth 1 m plus a back wall.
    local = np.zeros((num_points, 3))
    centres = np.zeros((num_bodies, 3))
    for body in range(num_bodies):
        idx = np.flatnonzero(labels == body)
        if body == 0:
            local[idx] = np.c_[rng.uniform(-0.45, 0.45, (idx.size, 2)), np.zeros(idx.size)]
            local[idx, 2] = 1.0 + 0.1 * rng.uniform(-1, 1, idx.size)
        else:
            centres[body] = [rng.uniform(-0.25, 0.25), rng.uniform(-0.25, 0.25), rng.uniform(0.7, 0.85)]
            half = rng.uniform(0.04, 0.09, size=3)
            local[idx] = rng.uniform(-1, 1, (idx.size, 3)) * half

    tilt = np.array([out_of_plane, out_of_plane, 1.0])
    world = np.zeros((num_points, num_frames, 3))
    for body in range(num_bodies):
        idx = labels == body
        if body == 0:
            world[idx] = local[idx][:, None, :]
            continue
        rot = _rotation(tilt * _smooth_path(rng, num_frames, 3, object_motion * 2.0))  # [T,3,3]
        trans = centres[body] + _smooth_path(rng, num_frames, 3, object_motion * 0.4)
        world[idx] = np.einsum("tij,nj->nti", rot, local[idx]) + trans[None]

    cam_rot = _rotation(tilt * _smooth_path(rng, num_frames, 3, camera_motion / 3))  # cam-to-world
    cam_pos = _smooth_path(rng, num_frames, 3, camera_motion)
    cam = np.einsum("tji,ntj->nti", cam_rot, world - cam_pos[None])  # world -> camera
    depth = cam[..., 2]
    safe = np.maximum(depth, 1e-3)
    tracks = np.stack(
        [focal * cam[..., 0] / safe + width / 2, focal * cam[..., 1] / safe + height / 2], -1
    )
    tracks += rng.normal(0, pixel_noise, tracks.shape)
    visible = (
        (depth > 0.05)
        & (tracks[..., 0] >= 0)
        & (tracks[..., 0] < width)
        & (tracks[..., 1] >= 0)
        & (tracks[..., 1] < height)
    )
    occluded = rng.random(num_points) < occlusion_fraction
    for i in np.flatnonzero(occluded):
        length = int(rng.uniform(0.1, 0.4) * num_frames)
        start = int(rng.integers(0, num_frames - length + 1))
        visible[i, start : start + length] = False
    return RigidScene(
        tracks=tracks.astype(np.float32),
        visible=visible,
        labels=labels.astype(np.int64),
        image_size=(int(height), int(width)),
    )


def adjusted_rand_index(truth: np.ndarray, predicted: np.ndarray) -> float:
    """Adjusted Rand index of two labelings [N] (1 = identical partitions, ~0 = chance)."""
    truth = np.asarray(truth)
    predicted = np.asarray(predicted)
    if truth.shape != predicted.shape:
        raise ValueError(f"labelings differ in shape: {truth.shape} vs {predicted.shape}")
    _, t = np.unique(truth, return_inverse=True)
    _, p = np.unique(predicted, return_inverse=True)
    table = np.zeros((t.max() + 1, p.max() + 1))
    np.add.at(table, (t, p), 1)

    def pairs(x: np.ndarray) -> float:
        return float((x * (x - 1) / 2).sum())

    index = pairs(table)
    a, b = pairs(table.sum(1)), pairs(table.sum(0))
    total = pairs(np.array([truth.size]))
    expected = a * b / total if total else 0.0
    top = (a + b) / 2
    if top == expected:
        return 1.0
    return (index - expected) / (top - expected)


@dataclass(frozen=True)
class ServoDemos:
    """Aligned tracks of one servo segment over several demos (wrist camera, 2D).

    tracks: [D, N, L, 2] float32, pixels (x, y); visible: [D, N, L] bool.
    labels: [N] int body per point: 0 gripper (static in the image), 1 the target (ends at
        the same image place in every demo), 2 the table (ends elsewhere in each demo),
        3 a distractor (moves at random).
    image_size: (H, W).
    """

    tracks: np.ndarray
    visible: np.ndarray
    labels: np.ndarray
    image_size: tuple[int, int]


TARGET_BODY = 1


def make_servo_demos(
    num_demos: int, num_points: int, length: int, seed: int, *,
    image_size: tuple[int, int] = (256, 256), pixel_noise: float = 0.7,
) -> ServoDemos:
    """A servo segment seen from a wrist camera in `num_demos` demos.

    The camera approaches the target from a different start in each demo and ends at the
    same pose relative to it (the funnel the paper's selection exploits): the target's
    points start displaced, turned and small, and end at one place; the table ends offset
    by the target's placement on it (different per demo); the gripper does not move in the
    image; a distractor moves at random. Points are tracked in every demo (same N).
    """
    rng = np.random.default_rng(seed)
    height, width = image_size
    share = np.array([0.15, 0.3, 0.4, 0.15])
    labels = np.sort(rng.choice(4, size=num_points, p=share))
    local = np.zeros((num_points, 2))
    for body, spread in enumerate((20.0, 30.0, 70.0, 18.0)):
        idx = labels == body
        local[idx] = rng.uniform(-spread, spread, (idx.sum(), 2))
    s = np.linspace(0, 1, length)
    ease = 3 * s**2 - 2 * s**3  # smooth start and stop
    tracks = np.zeros((num_demos, num_points, length, 2))
    target_end = np.array([width * 0.5, height * 0.45])
    for d in range(num_demos):
        heading = rng.uniform(0, 2 * np.pi)
        start_offset = rng.uniform(50, 90) * np.array([np.cos(heading), np.sin(heading)])
        start_angle = rng.uniform(-0.6, 0.6)
        # Where the target stands on the table: a different place in every demo.
        side = rng.uniform(0, 2 * np.pi)
        table_shift = rng.uniform(50, 90) * np.array([np.cos(side), np.sin(side)])
        centre = target_end + (1 - ease)[:, None] * start_offset
        angle = (1 - ease) * start_angle
        scale = 0.6 + 0.4 * ease
        rot = np.stack([np.stack([np.cos(angle), -np.sin(angle)], -1),
                        np.stack([np.sin(angle), np.cos(angle)], -1)], -2)  # [L,2,2]
        for body in range(4):
            idx = labels == body
            if body == 0:
                pos = np.array([width * 0.5, height * 0.9]) + local[idx][:, None, :] + 0 * s[:, None]
            elif body == 1:
                pos = centre + scale[:, None] * np.einsum("lij,nj->nli", rot, local[idx])
            elif body == 2:
                pos = centre + table_shift + scale[:, None] * np.einsum(
                    "lij,nj->nli", rot, local[idx] + 0.0
                )
            else:
                way = rng.uniform(0, 2 * np.pi)
                travel = rng.uniform(50, 90) * np.array([np.cos(way), np.sin(way)])
                wander = ease[:, None] * travel + _smooth_path(rng, length, 2, 10.0)
                pos = np.array([width * 0.3, height * 0.3]) + local[idx][:, None] + wander
            tracks[d, idx] = pos
    tracks += rng.normal(0, pixel_noise, tracks.shape)
    visible = (
        (tracks[..., 0] >= 0) & (tracks[..., 0] < width)
        & (tracks[..., 1] >= 0) & (tracks[..., 1] < height)
    )
    for d in range(num_demos):
        for i in np.flatnonzero(rng.random(num_points) < 0.1):
            span = int(rng.uniform(0.1, 0.3) * length)
            begin = int(rng.integers(0, length - span + 1))
            visible[d, i, begin : begin + span] = False
    return ServoDemos(tracks.astype(np.float32), visible, labels.astype(np.int64),
                      (int(height), int(width)))
