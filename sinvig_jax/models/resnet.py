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

import functools
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from sinvig_jax.models.dots import channel_dot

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
# How a convolution is computed (the same 'kernel' parameter, HWIO, either way): 'lax' = XLA's
# convolution (nn.Conv); 'dot' = one matrix product over the channels of every kernel tap at once: a
# 1x1 conv is a dot over the channels (of the strided input), a kxk conv gathers the k*k shifted
# (strided) views of the padded input along the channels (im2col) and multiplies them by the kernel
# as a (k*k*C_in, C_out) matrix. XLA:CPU runs a dot as one large GEMM, forward and backward, where
# its convolutions (and their input / filter gradients) fall well short of the matmul peak
# (benchmarks/bench_resnet.py --conv_impl).
CONV_IMPLS = ("lax", "dot")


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


def _taps(x: jnp.ndarray, k: int, s: int) -> list[jnp.ndarray]:
    """The k*k strided views of a padded NHWC `x` under a k x k / s window, in row-major tap order: tap
    (i, j) of output pixel (y, x) is input (s*y + i, s*x + j)."""
    ho, wo = (x.shape[1] - k) // s + 1, (x.shape[2] - k) // s + 1
    return [x[:, i:i + s * (ho - 1) + 1:s, j:j + s * (wo - 1) + 1:s] for i in range(k) for j in range(k)]


def _pad(x: jnp.ndarray, p: int, value: float = 0.0) -> jnp.ndarray:
    return jnp.pad(x, ((0, 0), (p, p), (p, p), (0, 0)), constant_values=value) if p else x


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2, 3))
def max_pool(x: jnp.ndarray, k: int, s: int, p: int) -> jnp.ndarray:
    """nn.max_pool(x, (k, k), (s, s), padding=[(p, p)] * 2) of an NHWC `x`, as the max of its k*k strided
    views (elementwise, one fusion) instead of XLA's reduce-window; its gradient goes to the first
    maximum of each window in row-major order, as reduce-window's select-and-scatter does, ties included,
    so values and gradients are the same bit for bit. On XLA:CPU ~3x faster forward + backward
    (the conv stem's 64x64x64 pool at batch 32)."""
    return functools.reduce(jnp.maximum, _taps(_pad(x, p, -jnp.inf), k, s))


def _max_pool_fwd(x, k, s, p):
    y = max_pool(x, k, s, p)
    return y, (x, y)


def _max_pool_bwd(k, s, p, res, g):
    x, y = res
    taps, taps_vjp = jax.vjp(lambda x: _taps(_pad(x, p, -jnp.inf), k, s), x)
    taken = jnp.zeros(y.shape, bool)
    cotangents = []
    for t in taps:  # each window's gradient to its first maximum
        hit = (t == y) & ~taken
        taken = taken | hit
        cotangents.append(jnp.where(hit, g, jnp.zeros_like(g)))
    return taps_vjp(cotangents)


max_pool.defvjp(_max_pool_fwd, _max_pool_bwd)


class DotConv(nn.Module):
    """A bias-free square convolution computed as one dot (`CONV_IMPLS` 'dot'), NHWC in and out. Its
    parameter is nn.Conv's: 'kernel' [k, k, C_in, features], lecun_normal, so checkpoints and
    initial values are the same under either implementation."""

    features: int
    kernel_size: int
    strides: int = 1
    padding: int = 0  # on every side of both spatial axes
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        k, s, p = self.kernel_size, self.strides, self.padding
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, x.shape[-1], self.features),
                            self.param_dtype)
        x, kernel = x.astype(self.dtype), kernel.astype(self.dtype)
        # the taps side by side along the channels, in the kernel's row-major (i, j, c) order
        taps = _taps(_pad(x, p), k, s)
        cols = taps[0] if len(taps) == 1 else jnp.concatenate(taps, axis=-1)
        return channel_dot(cols, kernel.reshape(-1, self.features), True)  # models/dots.py


def conv_layer(impl: str, features: int, k: int, s: int, padding: int, *, dtype: Any, param_dtype: Any,
               name: str) -> nn.Module:
    """The bias-free k x k / s convolution of `impl` (one of CONV_IMPLS), `padding` on every side."""
    if impl == "lax":
        return nn.Conv(features, (k, k), (s, s), padding=[(padding, padding)] * 2, use_bias=False,
                       dtype=dtype, param_dtype=param_dtype, name=name)
    if impl == "dot":
        return DotConv(features, k, s, padding, dtype=dtype, param_dtype=param_dtype, name=name)
    raise ValueError(f"unknown model.conv_impl {impl!r}; expected one of {CONV_IMPLS}")


def _conv_and_norm(block: nn.Module, train: bool):
    """The bias-free 'same' conv and the configured norm that every residual block is built from."""

    def conv(f: int, k: int, s: int, name: str) -> nn.Module:
        return conv_layer(block.conv_impl, f, k, s, k // 2, dtype=block.dtype, param_dtype=block.param_dtype,
                          name=name)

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
    conv_impl: str = "lax"  # one of CONV_IMPLS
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
    conv_impl: str = "lax"  # one of CONV_IMPLS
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
    conv_impl: str = "lax"  # one of CONV_IMPLS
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
            k, s, pad = 4, 4, 0
        else:
            k, s, pad = 7, 2, 3
        conv = conv_layer(self.conv_impl, self.width, k, s, pad, dtype=self.dtype, param_dtype=self.param_dtype,
                          name="stem_conv")
        x = nn.relu(norm_layer(self.norm, "stem_norm", conv(x), train=train, dtype=self.dtype,
                               param_dtype=self.param_dtype, groups=self.groups))
        if self.stem == "conv":
            x = max_pool(x, 3, 2, 1)
        for stage in range(self.num_stages):
            for i in range(counts[stage]):
                strides = 2 if (stage > 0 and i == 0) else 1
                x = block_cls(self.width * 2**stage, strides=strides, norm=self.norm,
                              groups=self.groups, conv_impl=self.conv_impl, dtype=self.dtype,
                              param_dtype=self.param_dtype, name=f"stage{stage + 1}_block{i + 1}")(x, train=train)
        return x
