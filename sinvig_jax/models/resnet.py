"""ResNet backbone (v1.5: stride on the 3x3 conv) producing a feature grid for the encoder.

The paper (and TiO/OFA-huge) uses ResNet-152 truncated after stage 3: stem 7x7/2 + maxpool, then
3/8/36 bottleneck blocks, giving stride 16 and 1024 channels (512 px -> 32x32 image tokens).
`num_stages` truncates the network; `width` is the base channel count (64 standard).

Normalisation is a config choice (`norm`):
- 'group' (default): GroupNorm. No batch statistics, so the model behaves identically at any
  per-device batch size, under FSDP/data sharding and in train/eval; the `batch_stats` collection
  does not exist, which keeps the trainer simple. This is why it is the default.
- 'batch': BatchNorm; running statistics live in the `batch_stats` collection and are updated only
  when `train=True` (the caller must pass `mutable=['batch_stats']`). Cross-device statistics are
  taken over whatever batch the jitted computation sees (global batch under jit + sharding).
  Closest to the published (ImageNet-pretrained) system.
- 'frozen_batch': BatchNorm that always uses its running statistics (never updated, as
  torchvision's FrozenBatchNorm2d for fine-tuning a pretrained backbone); the affine scale/bias
  remain ordinary parameters (freeze them in the optimizer if wanted).
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax.numpy as jnp

# depth -> (block type, blocks per stage)
RESNET_SPECS: dict[int, tuple[str, tuple[int, ...]]] = {
    10: ("basic", (1, 1, 1, 1)),  # one block per stage: small CPU models
    18: ("basic", (2, 2, 2, 2)),
    34: ("basic", (3, 4, 6, 3)),
    50: ("bottleneck", (3, 4, 6, 3)),
    101: ("bottleneck", (3, 4, 23, 3)),
    152: ("bottleneck", (3, 8, 36, 3)),
}
NORMS = ("batch", "group", "frozen_batch")
# The stem, both of stride 4: 'conv' = 7x7/2 conv + 3x3/2 max pool (torchvision / OFA, what pretrained
# backbones have); 'patch' = one 4x4/4 conv, non-overlapping patches (ConvNeXt's patchify stem), which
# skips the half-resolution activation and the max pool: at 96 px, width 16, batch 32 on 2 CPU
# cores the stem's forward+backward is 6 ms against 81, 51 of them the pool's (benchmarks/bench_resnet.py).
STEMS = ("conv", "patch")


def resnet_out_channels(depth: int, width: int, num_stages: int) -> int:
    """Channels of the last kept stage."""
    block, _ = RESNET_SPECS[depth]
    expansion = 4 if block == "bottleneck" else 1
    return width * 2 ** (num_stages - 1) * expansion


def resnet_stride(num_stages: int) -> int:
    """Total stride: stem (2) * maxpool (2) * one stride-2 stage transition per extra stage."""
    return 4 * 2 ** (num_stages - 1)


def norm_layer(kind: str, name: str, x: jnp.ndarray, *, train: bool, dtype: Any,
               param_dtype: Any, zero_init: bool = False, groups: int = 32) -> jnp.ndarray:
    """Applies the configured normalisation over the channel (last) axis (call inside a
    compact method: the layer becomes a child `name` of the calling module). GroupNorm uses
    gcd(groups, channels) groups: 32 as in Wu & He at standard widths; at width 16 that is one
    channel per group (instance norm), hence `groups` for narrow backbones."""
    scale_init = nn.initializers.zeros if zero_init else nn.initializers.ones
    if kind == "group":
        groups = math.gcd(groups, x.shape[-1])
        return nn.GroupNorm(num_groups=groups, epsilon=1e-5, scale_init=scale_init, dtype=dtype,
                            param_dtype=param_dtype, name=name)(x)
    if kind in ("batch", "frozen_batch"):
        use_running = (not train) or kind == "frozen_batch"
        return nn.BatchNorm(use_running_average=use_running, momentum=0.9, epsilon=1e-5,
                            scale_init=scale_init, dtype=dtype, param_dtype=param_dtype,
                            name=name)(x)
    raise ValueError(f"unknown norm {kind!r}; expected one of {NORMS}")


def _conv_and_norm(block: nn.Module, train: bool):
    """The bias-free 'same' conv and the configured norm that every residual block is built from."""

    def conv(f: int, k: int, s: int, name: str) -> nn.Conv:
        return nn.Conv(f, (k, k), (s, s), padding=[(k // 2, k // 2)] * 2, use_bias=False,
                       dtype=block.dtype, param_dtype=block.param_dtype, name=name)

    def norm(name: str, y: jnp.ndarray, zero_init: bool = False) -> jnp.ndarray:
        return norm_layer(block.norm, name, y, train=train, dtype=block.dtype,
                          param_dtype=block.param_dtype, zero_init=zero_init, groups=block.groups)

    return conv, norm


class BasicBlock(nn.Module):
    """Two 3x3 convs (ResNet-18/34)."""

    features: int
    strides: int = 1
    norm: str = "group"
    groups: int = 32
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray, *, train: bool) -> jnp.ndarray:
        conv, norm = _conv_and_norm(self, train)
        y = nn.relu(norm("norm1", conv(self.features, 3, self.strides, "conv1")(x)))
        # Zero-init the last scale so each block starts as the identity.
        y = norm("norm2", conv(self.features, 3, 1, "conv2")(y), zero_init=True)
        if x.shape[-1] != self.features or self.strides != 1:
            x = norm("proj_norm", conv(self.features, 1, self.strides, "proj")(x))
        return nn.relu(x + y)


class BottleneckBlock(nn.Module):
    """1x1 -> 3x3 (strided) -> 1x1 with 4x expansion (ResNet-50/101/152)."""

    features: int
    strides: int = 1
    norm: str = "group"
    groups: int = 32
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray, *, train: bool) -> jnp.ndarray:
        conv, norm = _conv_and_norm(self, train)
        out = self.features * 4
        y = nn.relu(norm("norm1", conv(self.features, 1, 1, "conv1")(x)))
        y = nn.relu(norm("norm2", conv(self.features, 3, self.strides, "conv2")(y)))
        y = norm("norm3", conv(out, 1, 1, "conv3")(y), zero_init=True)
        if x.shape[-1] != out or self.strides != 1:
            x = norm("proj_norm", conv(out, 1, self.strides, "proj")(x))
        return nn.relu(x + y)


class ResNet(nn.Module):
    """images [B,H,W,3] -> features [B, H/stride, W/stride, C] (see `resnet_stride/out_channels`)."""

    depth: int = 50
    width: int = 64
    num_stages: int = 4
    norm: str = "group"
    groups: int = 32  # GroupNorm groups at most (gcd with the channels)
    stem: str = "conv"  # one of STEMS
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray, *, train: bool = False) -> jnp.ndarray:
        if self.depth not in RESNET_SPECS:
            raise ValueError(f"unsupported resnet depth {self.depth}; use {sorted(RESNET_SPECS)}")
        if not 1 <= self.num_stages <= 4:
            raise ValueError(f"num_stages must be in 1..4, got {self.num_stages}")
        if self.stem not in STEMS:
            raise ValueError(f"unknown resnet stem {self.stem!r}; expected one of {STEMS}")
        block_kind, counts = RESNET_SPECS[self.depth]
        block_cls = BottleneckBlock if block_kind == "bottleneck" else BasicBlock
        x = x.astype(self.dtype)
        if self.stem == "patch":
            if x.shape[1] % 4 or x.shape[2] % 4:
                raise ValueError(f"the patch stem needs image sides divisible by 4, got {x.shape[1]}x{x.shape[2]}")
            conv = nn.Conv(self.width, (4, 4), (4, 4), padding="VALID", use_bias=False, dtype=self.dtype,
                           param_dtype=self.param_dtype, name="stem_conv")
        else:
            conv = nn.Conv(self.width, (7, 7), (2, 2), padding=[(3, 3), (3, 3)], use_bias=False,
                           dtype=self.dtype, param_dtype=self.param_dtype, name="stem_conv")
        x = nn.relu(norm_layer(self.norm, "stem_norm", conv(x), train=train, dtype=self.dtype,
                               param_dtype=self.param_dtype, groups=self.groups))
        if self.stem == "conv":
            x = nn.max_pool(x, (3, 3), strides=(2, 2), padding=[(1, 1), (1, 1)])
        for stage in range(self.num_stages):
            for i in range(counts[stage]):
                strides = 2 if (stage > 0 and i == 0) else 1
                x = block_cls(self.width * 2**stage, strides=strides, norm=self.norm,
                              groups=self.groups, dtype=self.dtype, param_dtype=self.param_dtype,
                              name=f"stage{stage + 1}_block{i + 1}")(x, train=train)
        return x
