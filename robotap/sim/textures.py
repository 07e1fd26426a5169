"""Procedural textures (numpy), so every object is trackable and looks unlike the others.

A point tracker needs local structure at several scales: these textures mix smooth colour
noise (coarse structure, helps after blur or at distance) with random high-contrast marks
(corners and blobs to lock onto). Each texture is a pure function of its seed.
All textures are [H, W, 3] uint8 RGB.
"""

from __future__ import annotations

import numpy as np


def value_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Smooth noise in [0, 1]: a random `cells` x `cells` grid, bilinearly upsampled to `size`."""
    grid = rng.random((cells + 1, cells + 1))
    u = np.linspace(0.0, cells, size, endpoint=False)
    i = u.astype(int)
    f = u - i
    f = f * f * (3 - 2 * f)  # smoothstep: no visible grid lines
    top = grid[i][:, i] * (1 - f)[None, :] + grid[i][:, i + 1] * f[None, :]
    bot = grid[i + 1][:, i] * (1 - f)[None, :] + grid[i + 1][:, i + 1] * f[None, :]
    return top * (1 - f)[:, None] + bot * f[:, None]


def object_texture(seed: int, base_rgb: tuple[float, float, float], size: int = 128) -> np.ndarray:
    """A saturated base colour with multi-scale noise and random dark/light marks."""
    rng = np.random.default_rng(seed)
    noise = 0.5 * value_noise(rng, size, 4) + 0.3 * value_noise(rng, size, 12) + 0.2 * rng.random(
        (size, size)
    )
    img = np.asarray(base_rgb)[None, None, :] * (0.55 + 0.6 * noise[..., None])
    yy, xx = np.mgrid[0:size, 0:size]
    for _ in range(14):
        cx, cy = rng.integers(0, size, 2)
        r = rng.integers(size // 24, size // 9)
        shade = rng.choice([0.08, 0.95])
        if rng.random() < 0.5:
            mask = (xx - cx) ** 2 + (yy - cy) ** 2 < r * r
        else:
            mask = (np.abs(xx - cx) < r) & (np.abs(yy - cy) < r // 2 + 1)
        img[mask] = shade * (0.6 + 0.4 * rng.random(3))
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def cube_faces(seed: int, base_rgb: tuple[float, float, float], size: int = 64) -> np.ndarray:
    """Six `object_texture` faces of one colour, each its own marks, stacked: [6 size, size, 3].

    A box with one image on all six faces shows the same patch on every side, which a point
    tracker cannot tell apart (parts made of such boxes look alike from many views)."""
    return np.concatenate([object_texture(seed * 10 + f, base_rgb, size) for f in range(6)])


def scatter_marks(img: np.ndarray, rng: np.random.Generator, count: int, max_radius: int,
                  shades: tuple[float, float], tint: tuple[float, float]) -> None:
    """Paint `count` marks into `img` ([S, S, 3] float, in place): discs or 2:1 bars of radius
    2..`max_radius` texels at random places, each dark or light (`shades`) times a random
    colour `tint[0] + tint[1] * U(0, 1)` per channel: corners and blobs at many scales."""
    size = img.shape[0]
    yy, xx = np.mgrid[0:size, 0:size]
    for _ in range(count):
        cx, cy = rng.integers(0, size, 2)
        rad = int(rng.integers(2, max_radius + 1))
        y0, y1, x0, x1 = max(0, cy - rad), min(size, cy + rad), max(0, cx - rad), min(size, cx + rad)
        wy, wx = yy[y0:y1, x0:x1] - cy, xx[y0:y1, x0:x1] - cx
        if rng.random() < 0.5:
            mask = wx**2 + wy**2 < rad * rad
        else:
            mask = (np.abs(wx) < rad) & (np.abs(wy) < max(1, rad // 2))
        img[y0:y1, x0:x1][mask] = rng.choice(shades) * (tint[0] + tint[1] * rng.random(3))


def target_texture(seed: int, size: int = 512) -> np.ndarray:
    """A target pad: rings and a cross under multi-scale colour noise and marks of many sizes.

    The rings make it read as a target; alone they are self-similar (a patch matches itself
    along its ring and at its mirror), which a tracker cannot tell apart. The noise octaves
    down to a few texels and ~600 marks from 2 to 12 texels give every patch its own look at
    any distance a wrist camera sees the pad from (0.5 m to a few cm: 512 texels over the
    pad keep detail under magnification).
    """
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    r = np.hypot(xx - size / 2 + 0.5, yy - size / 2 + 0.5) / (size / 2)
    rings = (np.floor(r * 5) % 2).astype(float)
    noise = (0.4 * value_noise(rng, size, 6) + 0.3 * value_noise(rng, size, 24)
             + 0.2 * value_noise(rng, size, 96) + 0.1 * rng.random((size, size)))
    img = np.stack([0.95 - 0.45 * rings, 0.45 + 0.5 * noise, 0.15 + 0.55 * rings * noise],
                   axis=-1) * (0.7 + 0.5 * noise[..., None])
    cross = (np.abs(xx - size / 2) < size / 40) | (np.abs(yy - size / 2) < size / 40)
    img[cross] = np.array([0.1, 0.1, 0.6]) * (0.6 + 0.8 * noise[cross][:, None])
    scatter_marks(img, rng, 600, max_radius=12, shades=(0.05, 1.0), tint=(0.5, 0.5))
    img[r > 0.97] = (0.05, 0.05, 0.05)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def table_texture(seed: int, size: int = 512) -> np.ndarray:
    """Light wood-like surface: low contrast grain plus sparse specks (trackable, not busy)."""
    rng = np.random.default_rng(seed)
    grain = value_noise(rng, size, 48)[:, :1] * np.ones((1, size))  # stripes along x
    noise = 0.6 * value_noise(rng, size, 24) + 0.4 * grain
    img = np.array([0.72, 0.6, 0.45])[None, None, :] * (0.8 + 0.3 * noise[..., None])
    specks = rng.random((size, size)) < 0.004
    img[specks] *= 0.5
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def path_board_texture(seed: int, size: int = 512, stripe_halfwidth: float = 0.04) -> np.ndarray:
    """A grey board with a dark stripe along its x axis (the press_slide path), under colour
    noise of several octaves and marks of many sizes off the stripe.

    `stripe_halfwidth` is a fraction of the board's extent in y (texture rows). Smooth noise
    alone (the board before) gave a point tracker nothing to hold: from the wrist camera the
    board was a featureless grey field and a line, which its points slid along."""
    rng = np.random.default_rng(seed)
    noise = (0.5 * value_noise(rng, size, 10) + 0.3 * value_noise(rng, size, 40)
             + 0.2 * rng.random((size, size)))
    img = (0.5 + 0.4 * noise)[..., None] * np.array([0.8, 0.9, 1.0])[None, None, :]
    scatter_marks(img, rng, 500, max_radius=10, shades=(0.08, 0.95), tint=(0.6, 0.4))
    rows = np.abs(np.arange(size) - size / 2 + 0.5) / size < stripe_halfwidth
    img[rows, size // 8 : size - size // 8] = (0.15, 0.1, 0.35)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)
