"""Procedural objects and backgrounds of the servo benchmark (pure numpy, a function of a seed).

The paper's ablation uses Google Scanned Objects over backgrounds cut from real demonstration
videos; neither is available here, so both are generated:

- an object is 1 to 3 textured primitives (box, ellipsoid, cylinder, capsule, sphere) stacked
  on or beside a main part, 4 to 11 cm across, every part with six distinct faces of
  `robotap.sim.textures.object_texture` (distinct faces, so that a face seen after a rotation
  is not confused with another);
- a background is one of four styles of busy texture (colour noise, clutter of rectangles and
  discs, wood grain with specks, noisy tiles): a distraction for the tracker, as the paper's
  real-scene backgrounds are.

Sizes are MuJoCo's: box and ellipsoid half-extents (3), cylinder (radius, half-height),
capsule (radius, half-length of the segment), sphere (radius); metres.
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import numpy as np

from robotap.sim import textures

__all__ = ["Part", "ObjectDesign", "design_object", "face_textures", "background_texture"]

Shape = Literal["box", "ellipsoid", "cylinder", "capsule", "sphere"]
_MAIN_SHAPES: tuple[Shape, ...] = ("box", "ellipsoid", "cylinder", "capsule", "box")
_EXTRA_SHAPES: tuple[Shape, ...] = ("box", "ellipsoid", "cylinder", "capsule", "sphere")


class Part(NamedTuple):
    """One primitive of an object, in the object's frame (z up, origin on the ground plane).

    shape: MuJoCo geom type. size: [3] MuJoCo size (unused entries 0). pos: [3] centre.
    quat: [4] (w, x, y, z) orientation. rgb: base colour in [0, 1]. texture_seed: seed of its
    six faces.
    """

    shape: Shape
    size: tuple[float, float, float]
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    rgb: tuple[float, float, float]
    texture_seed: int


class ObjectDesign(NamedTuple):
    """parts: the primitives. centre: [3] the centre of the object's bounding box (the point the
    benchmark's camera poses are defined about). extent: largest side of the bounding box, m."""

    parts: tuple[Part, ...]
    centre: tuple[float, float, float]
    extent: float


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def _lying_quat(yaw: float) -> tuple[float, float, float, float]:
    """A cylinder/capsule axis turned from z onto the ground plane, then turned by `yaw`."""
    qx = (math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0)  # 90 deg about x
    qz = _yaw_quat(yaw)
    w1, x1, y1, z1 = qz
    w2, x2, y2, z2 = qx
    return (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)


def _half_extents(shape: Shape, size: tuple[float, float, float], lying: bool,
                  yaw: float) -> np.ndarray:
    """Axis-aligned half extents [3] of a part (conservative for a yawed box)."""
    if shape in ("box", "ellipsoid"):
        hx, hy, hz = size
    elif shape == "sphere":
        hx = hy = hz = size[0]
    else:
        r, h = size[0], size[1] + (size[0] if shape == "capsule" else 0.0)
        hx, hy, hz = (h, r, r) if lying else (r, r, h)
    c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
    return np.array([c * hx + s * hy, s * hx + c * hy, hz])


def _random_part_size(rng: np.random.Generator, shape: Shape, scale: float
                      ) -> tuple[float, float, float]:
    if shape in ("box", "ellipsoid"):
        a, b, c = scale * rng.uniform(0.45, 1.0, 3)
        return (float(a), float(b), float(c))
    if shape == "sphere":
        return (float(scale * rng.uniform(0.5, 0.9)), 0.0, 0.0)
    return (float(scale * rng.uniform(0.35, 0.6)), float(scale * rng.uniform(0.5, 1.0)), 0.0)


def _random_rgb(rng: np.random.Generator) -> tuple[float, float, float]:
    hue = rng.uniform(0.0, 1.0)
    # A saturated colour from the hue wheel: the textures' marks give the structure.
    rgb = np.clip(np.abs((hue * 6.0 + np.array([0.0, 4.0, 2.0])) % 6.0 - 3.0) - 1.0, 0.0, 1.0)
    rgb = 0.25 + 0.7 * rgb
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]))


def design_object(seed: int) -> ObjectDesign:
    """A procedural object resting on the ground plane z = 0 (deterministic in `seed`)."""
    rng = np.random.default_rng([seed, 0x0B1])
    parts: list[Part] = []
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)

    def add(shape: Shape, size: tuple[float, float, float], xy: np.ndarray, z_bottom: float,
            lying: bool, yaw: float) -> np.ndarray:
        nonlocal lo, hi
        half = _half_extents(shape, size, lying, yaw)
        centre = np.array([xy[0], xy[1], z_bottom + half[2]])
        quat = _lying_quat(yaw) if lying else _yaw_quat(yaw)
        parts.append(Part(shape, size, (float(centre[0]), float(centre[1]), float(centre[2])),
                          quat, _random_rgb(rng), int(rng.integers(0, 2**31 - 1))))
        lo = np.minimum(lo, centre - half)
        hi = np.maximum(hi, centre + half)
        return half

    main: Shape = _MAIN_SHAPES[int(rng.integers(len(_MAIN_SHAPES)))]
    scale = float(rng.uniform(0.022, 0.04))
    lying = main in ("cylinder", "capsule") and bool(rng.random() < 0.5)
    main_half = add(main, _random_part_size(rng, main, scale), np.zeros(2), 0.0, lying,
                    float(rng.uniform(-math.pi, math.pi)))
    for _ in range(int(rng.integers(0, 3))):
        shape: Shape = _EXTRA_SHAPES[int(rng.integers(len(_EXTRA_SHAPES)))]
        size = _random_part_size(rng, shape, scale * float(rng.uniform(0.4, 0.7)))
        if rng.random() < 0.5:  # on top of the main part
            xy = rng.uniform(-0.6, 0.6, 2) * main_half[:2]
            bottom = float(2.0 * main_half[2]) * 0.95
        else:  # beside it, on the ground
            angle = rng.uniform(-math.pi, math.pi)
            reach = float(np.max(main_half[:2])) + scale * 0.5
            xy = reach * np.array([math.cos(angle), math.sin(angle)])
            bottom = 0.0
        add(shape, size, xy, bottom, False, float(rng.uniform(-math.pi, math.pi)))
    centre = 0.5 * (lo + hi)
    return ObjectDesign(tuple(parts), (float(centre[0]), float(centre[1]), float(centre[2])),
                        float(np.max(hi - lo)))


def face_textures(seed: int, rgb: tuple[float, float, float], size: int = 128) -> np.ndarray:
    """Six distinct faces of one part, stacked as MuJoCo reads a cube texture: [6 * size, size,
    3] uint8."""
    faces = [textures.object_texture(seed * 7 + k, rgb, size=size) for k in range(6)]
    return np.ascontiguousarray(np.concatenate(faces, axis=0))


_BACKGROUND_STYLES = ("noise", "clutter", "wood", "tiles")


def background_texture(seed: int, size: int = 512) -> np.ndarray:
    """A busy background [size, size, 3] uint8; the style cycles with the seed."""
    rng = np.random.default_rng([seed, 0xB6])
    style = _BACKGROUND_STYLES[seed % len(_BACKGROUND_STYLES)]
    base = rng.uniform(0.25, 0.75, 3)
    if style == "noise":
        n = [textures.value_noise(rng, size, c) for c in (4, 16, 48)]
        img = np.stack([0.45 * n[0] + 0.35 * n[1] + 0.2 * n[2] for _ in range(3)], axis=-1)
        img = img * (0.6 + 0.8 * base)
    elif style == "clutter":
        img = np.ones((size, size, 3)) * base * 0.8
        yy, xx = np.mgrid[0:size, 0:size]
        for _ in range(160):
            cx, cy = rng.integers(0, size, 2)
            r = int(rng.integers(size // 60, size // 10))
            colour = rng.uniform(0.05, 0.95, 3)
            if rng.random() < 0.5:
                mask = (xx - cx) ** 2 + (yy - cy) ** 2 < r * r
            else:
                mask = (np.abs(xx - cx) < r) & (np.abs(yy - cy) < int(r * rng.uniform(0.3, 1.0)))
            img[mask] = colour
    elif style == "wood":
        grain = textures.value_noise(rng, size, 64)[:, :1] * np.ones((1, size))
        noise = 0.5 * textures.value_noise(rng, size, 20) + 0.5 * grain
        img = (np.array([0.65, 0.5, 0.35]) * (0.6 + 0.7 * base))[None, None] * (
            0.7 + 0.5 * noise[..., None])
        specks = rng.random((size, size)) < 0.01
        img[specks] *= 0.4
    else:
        cells = int(rng.integers(6, 14))
        yy, xx = np.mgrid[0:size, 0:size] * cells // size
        colours = rng.uniform(0.1, 0.9, (cells + 1, cells + 1, 3))
        img = colours[yy, xx] * (0.75 + 0.5 * textures.value_noise(rng, size, 32)[..., None])
    return (np.clip(img, 0.0, 1.0) * 255).astype(np.uint8)
