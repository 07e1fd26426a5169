"""The parameter tree of TAPIR: every haiku module path, its arrays and their shapes.

The official checkpoints store `params[module][name]` (SPEC §2, §17). `parameter_shapes` is
the exact list a checkpoint of a given variant must supply; `prepare_params` turns that tree
into the pytree the model functions take (mixer blocks stacked for `lax.scan`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp
import numpy as np

from robotap.algorithms.tapir.config import (
    FEATURE_DIM,
    LOWRES_DIM,
    MIXER_EXPANSION,
    MIXER_HIDDEN_DIM,
    MIXER_OUTPUT_DIM,
    NUM_EXTRA_CONV_LAYERS,
    NUM_MIXER_BLOCKS,
    RESNET_STEM_WIDTH,
    RESNET_WIDTHS,
    TapirConfig,
)

RESNET = "tapir/~/resnet/~/"
MIXER = "tapir/~/pips_mlp_mixer"
EXTRA = "tapir/~/extra_convs"

RawParams = Mapping[str, Mapping[str, Any]]
"""`{module_path: {param_name: array}}`, the tree inside an official checkpoint."""


def mixer_block_name(i: int) -> str:
    """Haiku names the 12 mixer blocks `block`, `block_1`, ..., `block_11`."""
    return "block" if i == 0 else f"block_{i}"


def _indexed(base: str, i: int) -> str:
    return base if i == 0 else f"{base}_{i}"


def resnet_block_path(group: int, block: int) -> str:
    return f"{RESNET}block_group_{group}/~/block_{block}/~/"


def parameter_shapes(config: TapirConfig) -> dict[str, tuple[int, ...]]:
    """Every `"<module>/<name>"` of `config`'s checkpoint with its shape (all float32)."""
    shapes: dict[str, tuple[int, ...]] = {f"{RESNET}initial_conv/w": (7, 7, 3, RESNET_STEM_WIDTH)}
    c_in = RESNET_STEM_WIDTH
    for g, c_out in enumerate(RESNET_WIDTHS):
        for b in range(2):
            p = resnet_block_path(g, b)
            cin_b = c_in if b == 0 else c_out
            shapes[p + "conv_0/w"] = (3, 3, cin_b, c_out)
            shapes[p + "conv_1/w"] = (3, 3, c_out, c_out)
            if b == 0:
                shapes[p + "shortcut_conv/w"] = (1, 1, cin_b, c_out)
            for name, width in (("instancenorm_0", cin_b), ("instancenorm_1", c_out)):
                shapes[p + name + "/scale"] = (width,)
                shapes[p + name + "/offset"] = (width,)
        c_in = c_out
    heads = {
        "cost_volume_regression_1": ((3, 3, 1, 16), 16),
        "cost_volume_regression_2": ((3, 3, 16, 1), 1),
        "cost_volume_occlusion_1": ((3, 3, 16, 32), 32),
        "cost_volume_occlusion_2": ((32, 16), 16),
        "occlusion_out": ((16, 2), 2),
    }
    for module, (w, b) in heads.items():
        shapes[f"tapir/~/{module}/w"] = w
        shapes[f"tapir/~/{module}/b"] = (b,)
    hidden, wide = MIXER_HIDDEN_DIM, MIXER_HIDDEN_DIM * MIXER_EXPANSION
    shapes[f"{MIXER}/linear/w"] = (config.mixer_input_dim, hidden)
    shapes[f"{MIXER}/linear/b"] = (hidden,)
    for i in range(NUM_MIXER_BLOCKS):
        p = f"{MIXER}/{mixer_block_name(i)}/"
        shapes[p + "layer_norm/scale"] = (hidden,)
        shapes[p + "layer_norm_1/scale"] = (hidden,)
        for conv in ("mlp1_up", "mlp1_up_1"):
            shapes[p + conv + "/w"] = (3, 1, wide)
            shapes[p + conv + "/b"] = (wide,)
        shapes[p + "mlp2_up/w"] = (hidden, wide)
        shapes[p + "mlp2_up/b"] = (wide,)
        shapes[p + "mlp2_down/w"] = (wide, hidden)
        shapes[p + "mlp2_down/b"] = (hidden,)
    shapes[f"{MIXER}/layer_norm/scale"] = (hidden,)
    shapes[f"{MIXER}/linear_1/w"] = (hidden, MIXER_OUTPUT_DIM)
    shapes[f"{MIXER}/linear_1/b"] = (MIXER_OUTPUT_DIM,)
    if config.extra_convs:
        wide_conv = LOWRES_DIM * 4
        for layer in range(NUM_EXTRA_CONV_LAYERS):
            ln = f"{EXTRA}/{_indexed('layer_norm', layer)}"
            shapes[ln + "/scale"] = (LOWRES_DIM,)
            shapes[ln + "/offset"] = (LOWRES_DIM,)
            up = f"{EXTRA}/{_indexed('conv2_d', 2 * layer)}"
            down = f"{EXTRA}/{_indexed('conv2_d', 2 * layer + 1)}"
            shapes[up + "/w"] = (3, 3, LOWRES_DIM, wide_conv)
            shapes[up + "/b"] = (wide_conv,)
            shapes[down + "/w"] = (3, 3, wide_conv, LOWRES_DIM)
            shapes[down + "/b"] = (LOWRES_DIM,)
    assert FEATURE_DIM == 384
    return shapes


def split_key(key: str) -> tuple[str, str]:
    """`"a/b/w"` -> (`"a/b"`, `"w"`)."""
    module, _, name = key.rpartition("/")
    return module, name


def group_major(a: jnp.ndarray) -> jnp.ndarray:
    """Reorder the last axis of a mixer's 2048-wide channels from 4c+m to m*512+c.

    Between the x4 depthwise conv and the group sum every op is per channel, so the order is
    free; group-major keeps the 512 channels innermost, which vectorises on CPU. `ungroup`
    restores the checkpoint's order (used for the causal state in the reference layout).
    """
    lead = a.shape[:-1]
    return a.reshape(*lead, MIXER_HIDDEN_DIM, MIXER_EXPANSION).swapaxes(-1, -2).reshape(*lead, -1)


def ungroup(a):
    """Inverse of `group_major` (works on numpy and jax arrays)."""
    lead = a.shape[:-1]
    return a.reshape(*lead, MIXER_EXPANSION, MIXER_HIDDEN_DIM).swapaxes(-1, -2).reshape(*lead, -1)


def prepare_params(raw: RawParams, config: TapirConfig, dtype: Any = jnp.float32) -> dict:
    """The pytree the model functions take, from a validated checkpoint tree.

    Mixer blocks are a list of 12 dicts (unrolled: slicing stacked weights inside a loop makes
    XLA copy every matmul kernel on every call); depthwise kernels
    (3, 1, C) become (3, C) in group-major channel order (`group_major`). `dtype` applies to
    the mixer's four matmul kernels only (bfloat16: the reduced-precision mode, where CPUs with
    AMX run those matmuls about 3x faster; XLA's bf16 convs are no faster on CPU, so the
    backbone and heads stay float32). Norms, biases and depthwise kernels stay float32.
    """

    def get(module: str, name: str, cast: bool = False) -> jnp.ndarray:
        a = np.asarray(raw[module][name], dtype=np.float32)
        return jnp.asarray(a, dtype=dtype if cast else jnp.float32)

    resnet: dict[str, dict[str, jnp.ndarray]] = {}
    for module, entries in raw.items():
        if module.startswith(RESNET):
            suffix = module[len(RESNET):]
            resnet[suffix] = {n: get(module, n) for n in entries}
    heads = {
        m: {"w": get(f"tapir/~/{m}", "w"), "b": get(f"tapir/~/{m}", "b")}
        for m in (
            "cost_volume_regression_1",
            "cost_volume_regression_2",
            "cost_volume_occlusion_1",
            "cost_volume_occlusion_2",
            "occlusion_out",
        )
    }
    blocks: list[dict[str, jnp.ndarray]] = []
    for i in range(NUM_MIXER_BLOCKS):
        p = f"{MIXER}/{mixer_block_name(i)}/"
        entries = {
            "ln0_scale": get(p + "layer_norm", "scale"),
            "ln1_scale": get(p + "layer_norm_1", "scale"),
            "dw1_w": group_major(get(p + "mlp1_up", "w")[:, 0, :]),
            "dw1_b": group_major(get(p + "mlp1_up", "b")),
            "dw2_w": group_major(get(p + "mlp1_up_1", "w")[:, 0, :]),
            "dw2_b": group_major(get(p + "mlp1_up_1", "b")),
            "up_w": get(p + "mlp2_up", "w", cast=True),
            "up_b": get(p + "mlp2_up", "b"),
            "down_w": get(p + "mlp2_down", "w", cast=True),
            "down_b": get(p + "mlp2_down", "b"),
        }
        blocks.append(entries)
    mixer = {
        "linear_w": get(f"{MIXER}/linear", "w", cast=True),
        "linear_b": get(f"{MIXER}/linear", "b"),
        "blocks": blocks,
        "ln_scale": get(f"{MIXER}/layer_norm", "scale"),
        "out_w": get(f"{MIXER}/linear_1", "w", cast=True),
        "out_b": get(f"{MIXER}/linear_1", "b"),
    }
    extra: list[dict[str, jnp.ndarray]] = []
    if config.extra_convs:
        for layer in range(NUM_EXTRA_CONV_LAYERS):
            ln = f"{EXTRA}/{_indexed('layer_norm', layer)}"
            up = f"{EXTRA}/{_indexed('conv2_d', 2 * layer)}"
            down = f"{EXTRA}/{_indexed('conv2_d', 2 * layer + 1)}"
            extra.append(
                {
                    "ln_scale": get(ln, "scale"),
                    "ln_offset": get(ln, "offset"),
                    "up_w": get(up, "w"),
                    "up_b": get(up, "b"),
                    "down_w": get(down, "w"),
                    "down_b": get(down, "b"),
                }
            )
    return {"resnet": resnet, "extra_convs": extra, "heads": heads, "mixer": mixer}
