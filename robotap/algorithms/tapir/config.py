"""TAPIR / BootsTAPIR model flags: the four released variants and what the weights imply.

All released checkpoints share one architecture (SPEC §1). Only four flags differ, and two of
them (`use_causal_conv`, `softmax_temperature`) cannot be read from the weights.
"""

from __future__ import annotations

from typing import Annotated

import msgspec

# Architecture constants shared by every released model (SPEC §1). They size the parameter
# tree, so a checkpoint that disagrees with them is rejected by the loader.
NUM_MIXER_BLOCKS = 12
MIXER_HIDDEN_DIM = 512
MIXER_EXPANSION = 4  # mlp1_up multiplier and mlp2 width factor: 512 -> 2048
PATCH_SIZE = 7
PATCH_RADIUS = PATCH_SIZE // 2
HIRES_DIM = 128
LOWRES_DIM = 256
FEATURE_DIM = HIRES_DIM + LOWRES_DIM  # 384, the per-frame track feature
MIXER_OUTPUT_DIM = 4 + FEATURE_DIM  # dx, dy, d_occ, d_expd, d_feat
INITIAL_RESOLUTION = (256, 256)
NUM_EXTRA_CONV_LAYERS = 5
RESNET_WIDTHS = (64, 128, 256, 256)
RESNET_STRIDES = (1, 2, 2, 1)
RESNET_STEM_WIDTH = 64


class TapirConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Constructor flags of one TAPIR variant (hashable: it is a static jit argument).

    use_causal_conv: temporal convs pad 2 frames before and 0 after (online models).
    pyramid_level: extra 2x2-pooled lowres correlation levels (0 or 1 in releases).
    extra_convs: BootsTAPIR's 5 residual conv layers on the lowres grid.
    softmax_temperature: scale of the initial heatmap logits (20 TAPIR, 10 BootsTAPIR).
    num_pips_iter: refinement iterations per resolution.
    """

    use_causal_conv: bool = True
    pyramid_level: Annotated[int, msgspec.Meta(ge=0, le=3)] = 1
    extra_convs: bool = False
    softmax_temperature: Annotated[float, msgspec.Meta(gt=0.0)] = 20.0
    num_pips_iter: Annotated[int, msgspec.Meta(ge=1, le=16)] = 4

    @property
    def mixer_input_dim(self) -> int:
        """4 + 384 + 49 * (2 + pyramid_level): 535 for level 1, 486 for level 0."""
        return 4 + FEATURE_DIM + PATCH_SIZE * PATCH_SIZE * (2 + self.pyramid_level)

    @property
    def family(self) -> str:
        return "bootstapir" if self.extra_convs else "tapir"

    @property
    def variant(self) -> str:
        """`causal_tapir`, `causal_bootstapir`, `tapir` or `bootstapir`."""
        return ("causal_" if self.use_causal_conv else "") + self.family


# The released checkpoints (SPEC §1): file name -> flags.
RELEASED_CHECKPOINTS: dict[str, TapirConfig] = {
    "causal_tapir_checkpoint.npy": TapirConfig(True, 1, False, 20.0),
    "causal_bootstapir_checkpoint.npy": TapirConfig(True, 1, True, 10.0),
    "tapir_checkpoint_panning.npy": TapirConfig(False, 0, False, 20.0),
    "bootstapir_checkpoint_v2.npy": TapirConfig(False, 1, True, 10.0),
}

VARIANTS = ("causal_tapir", "causal_bootstapir", "tapir", "bootstapir")


def softmax_temperature_for(extra_convs: bool) -> float:
    """10 for BootsTAPIR, 20 for TAPIR, as the JAX demos pass them (SPEC §1)."""
    return 10.0 if extra_convs else 20.0


def pyramid_level_from_mixer_width(in_width: int) -> int:
    """Invert 4 + 384 + 49 * (2 + level); raises ValueError for a width no level gives."""
    level, rem = divmod(in_width - 4 - FEATURE_DIM, PATCH_SIZE * PATCH_SIZE)
    level -= 2
    if rem or level < 0:
        raise ValueError(
            f"mixer input width {in_width} is not 4 + 384 + 49 * (2 + pyramid_level) for any level >= 0"
        )
    return level
