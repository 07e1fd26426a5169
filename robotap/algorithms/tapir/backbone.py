"""Per-frame feature extractor: pre-activation ResNet (instance norm) and BootsTAPIR extra convs.

SPEC §5-§7. Frames are independent; the batch axis holds frames.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
from jax import nn

from robotap.algorithms.tapir.config import RESNET_STRIDES, RESNET_WIDTHS
from robotap.algorithms.tapir.layers import (
    conv2d,
    gelu,
    instance_norm,
    l2_normalize,
    layer_norm,
)


class BackboneOutputs(NamedTuple):
    """Raw backbone outputs of F frames (no normalisation).

    initial_conv: [F, H/2, W/2, 64]; units[g]: output of block group g,
    [F, H/2, W/2, 64], [F, H/4, W/4, 128], [F, H/8, W/8, 256], [F, H/8, W/8, 256].
    """

    initial_conv: jax.Array
    units: tuple[jax.Array, ...]


def _resnet_block(x: jax.Array, p: dict, stride: int, projection: bool) -> jax.Array:
    a = nn.relu(instance_norm(x, p["instancenorm_0"]["scale"], p["instancenorm_0"]["offset"]))
    # The projection reads the pre-activated a; the identity shortcut reads the raw x.
    shortcut = conv2d(a, p["shortcut_conv"]["w"], stride=stride) if projection else x
    h = conv2d(a, p["conv_0"]["w"], stride=stride)
    h = nn.relu(instance_norm(h, p["instancenorm_1"]["scale"], p["instancenorm_1"]["offset"]))
    h = conv2d(h, p["conv_1"]["w"])
    return h + shortcut


def resnet(resnet_params: dict, frames: jax.Array) -> BackboneOutputs:
    """frames: [F, H, W, 3] float32 in [-1, 1], H and W multiples of 8."""
    x = conv2d(frames, resnet_params["initial_conv"]["w"], stride=2)
    stem = x
    units = []
    for g, (_, stride) in enumerate(zip(RESNET_WIDTHS, RESNET_STRIDES, strict=True)):
        for b in range(2):
            prefix = f"block_group_{g}/~/block_{b}/~/"
            p = {
                name: resnet_params[prefix + name]
                for name in ("conv_0", "conv_1", "shortcut_conv", "instancenorm_0", "instancenorm_1")
                if prefix + name in resnet_params
            }
            x = _resnet_block(x, p, stride if b == 0 else 1, projection=(b == 0))
        units.append(x)
    return BackboneOutputs(stem, tuple(units))


def extra_convs(layers: list[dict], x: jax.Array) -> jax.Array:
    """BootsTAPIR's 5 residual layers on lowres [F, h, w, 256]; the residual adds to LN(x)."""
    for p in layers:
        x = layer_norm(x, p["ln_scale"], p["ln_offset"])
        r = gelu(conv2d(x, p["up_w"], p["up_b"]))
        x = x + conv2d(r, p["down_w"], p["down_b"])
    return x


class FeatureGrid(NamedTuple):
    """L2-normalised feature grids of F frames at one resolution (H, W).

    lowres: [F, H/8, W/8, 256] (stride 8); hires: [F, H/4, W/4, 128] (stride 4).
    """

    lowres: jax.Array
    hires: jax.Array


def feature_grid(params: dict, frames: jax.Array) -> FeatureGrid:
    """frames: [F, H, W, 3] float32 in [-1, 1] -> normalised lowres and hires grids."""
    out = resnet(params["resnet"], frames)
    lowres = out.units[3]
    if params["extra_convs"]:
        lowres = extra_convs(params["extra_convs"], lowres)
    return FeatureGrid(l2_normalize(lowres), l2_normalize(out.units[1]))
