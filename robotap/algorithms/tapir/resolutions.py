"""Which resolutions TAPIR works at for a given input size (SPEC §4, §11)."""

from __future__ import annotations

import math

import jax

from robotap.algorithms.tapir.config import INITIAL_RESOLUTION


def refinement_resolutions(height: int, width: int) -> list[tuple[int, int]]:
    """Default refinement resolutions for a (height, width) video.

    256x256 gives [(256, 256)]; larger inputs get L = ceil(max(log2(h/256), log2(w/256))) + 1
    levels growing geometrically from 256 to the input size, each a multiple of 8.
    """
    base_h, base_w = INITIAL_RESOLUTION
    if (height, width) == (base_h, base_w):
        return [(base_h, base_w)]
    levels = math.ceil(max(math.log2(height / base_h), math.log2(width / base_w))) + 1
    if levels <= 1:
        return [(base_h, base_w)]
    out = []
    for i in range(levels):
        f = i / (levels - 1)
        h = int(base_h * (height / base_h) ** f // 8 * 8)
        w = int(base_w * (width / base_w) ** f // 8 * 8)
        out.append((h, w))
    return out


def resize_video(frames: jax.Array, size: tuple[int, int]) -> jax.Array:
    """Bilinear with antialias (jax.image.resize's default); identity at the same size."""
    t, h, w, c = frames.shape
    if (h, w) == tuple(size):
        return frames
    return jax.image.resize(frames, (t, size[0], size[1], c), method="bilinear", antialias=True)


def check_size(height: int, width: int, what: str = "video") -> None:
    if height % 8 or width % 8:
        raise ValueError(f"{what}: every TAPIR resolution must be a multiple of 8, got {height}x{width}")
