"""Transformer building blocks: attention (with KV cache), NormFormer FFN, pre-LN layers.

Positions. OFA feeds positions only as attention biases: absolute 1-D text / 2-D image embeddings
projected through extra q/k matrices into a bias shared by all layers, PLUS per-layer relative
bias tables. Here the absolute part is simplified: learned absolute positions are ADDED to the
embeddings (1-D for text, row + column for the image grid; see `encdec.py`), ~5M fewer parameters
at huge scale (OFA's position q/k projections). The relative part is OFA's, behind the config
switch `rel_pos_bias` (default off: on the tabletop R0 the two measured equal, BENCHMARKS.md):
- every encoder layer has two zero-initialised tables (as OFA): `text_rel_pos` [2*256-1, H]
  indexed by the signed text distance (query - key) in OFA's log buckets (`text_rel_buckets`:
  exact up to +-128, log-spaced up to +-1023, clamped beyond; token_bucket_size 256), and
  `image_rel_pos` [(2G-1)^2, H] indexed by the 2-D grid offset (dy, dx) of two image tokens
  (G = the configured image grid; OFA uses a fixed 42-wide bucket grid, which only adds unused
  rows). Text<->image pairs get no relative bias, as in OFA (they only see the absolute positions);
- every decoder layer has its own `text_rel_pos` for its causal self-attention;
- the bias [H, Tq, Tk] (float32) is added to the scaled attention logits before masking, per
  head, shared by the batch. Text positions count from the first text token and pads sit at the
  end, so padding invariance still holds exactly (pads are masked out of every attention). A
  cached decoding step at position p uses bias row p against all cache slots.

NormFormer extras (`normformer=True`): LayerNorm after each attention, LayerNorm on the FFN hidden
layer and a learned per-head scale on the attention output. Blocks are pre-LN. GELU uses the tanh
approximation (OFA: erf form; the erf form made the CPU train step ~1.7x slower).

Switches from small-transformer speed runs (off by default, OFA has none of them): `qk_norm` (an
RMSNorm over each head's query and key before the dot product, so attention logits stay bounded),
`ffn_activation='relu2'` (squared ReLU instead of GELU) and `zero_init_out` (each attention's output
projection and each FFN's second matrix start at zero, so every residual branch starts as the identity).

Decoding cache (flax 'cache' collection, written only with `decode=True`):
- self-attention: `cached_key`/`cached_value` [B, max_len, H, Dh], allocated by a first "prefill"
  call on a [B, max_len] input (its output is discarded), then updated one position per call at
  `cache_index`, which the decoder tracks (one scalar for all layers, see `encdec.Decoder`);
- cross-attention: `cached_key`/`cached_value` [B, S, H, Dh] computed ONCE from the encoder output
  during the prefill call; later calls never look at the encoder output again.
Every per-layer cache array has the batch as leading axis (so beam search can tile it).
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

NEG_INF = -1e9  # added to masked attention logits (in float32)

dense_init = nn.initializers.xavier_uniform()


# Relative-position buckets (config.rel_pos_bias), as OFA's make_token_bucket_position with its
# defaults token_bucket_size=256 and max_position=1024.
TEXT_BUCKETS = 256
TEXT_MAX_DISTANCE = 1024
NUM_TEXT_REL = 2 * TEXT_BUCKETS - 1  # signed buckets -255..255


def _abs_distance_buckets() -> np.ndarray:
    """Bucket of each |distance| 0..TEXT_MAX_DISTANCE-1 (OFA's formula, float32 like OFA's torch)."""
    mid = TEXT_BUCKETS // 2
    dist = np.arange(TEXT_MAX_DISTANCE)
    safe = np.maximum(dist, mid).astype(np.float32)  # the log branch is only taken above mid
    scale = np.float32(math.log((TEXT_MAX_DISTANCE - 1) / mid))
    log_pos = mid + np.ceil(np.log(safe / np.float32(mid)) / scale * (mid - 1))
    return np.minimum(np.where(dist <= mid, dist, log_pos), TEXT_BUCKETS - 1).astype(np.int32)


_ABS_BUCKETS = _abs_distance_buckets()


def text_rel_buckets(rel: jnp.ndarray) -> jnp.ndarray:
    """Signed relative distance (query - key; int array, may be traced) -> row of a
    [NUM_TEXT_REL, H] table. A lookup into a precomputed table, so traced (cached decoding) and
    static (full forward) positions always get the same bucket."""
    rel = jnp.asarray(rel, jnp.int32)
    bucket = jnp.asarray(_ABS_BUCKETS)[jnp.minimum(jnp.abs(rel), TEXT_MAX_DISTANCE - 1)]
    return jnp.sign(rel) * bucket + TEXT_BUCKETS - 1


def num_image_rel(grid: int) -> int:
    """Rows of the image relative-position table: one per 2-D offset on a grid x grid image."""
    return (2 * grid - 1) ** 2


def encoder_rel_index(h: int, w: int, grid: int, text_len: int) -> jnp.ndarray:
    """[S, S] int32 rows (S = h*w + text_len: image tokens row-major, then text) into an encoder
    layer's concatenated table [text_rel_pos; image_rel_pos; zero row] (see `rel_pos_bias`):
    text pairs by bucketed distance, image pairs by (dy, dx) on the grid, text<->image pairs the
    zero row (no relative bias, as OFA)."""
    pos = jnp.arange(h * w)
    row, col = pos // w, pos % w
    span = 2 * grid - 1
    image = NUM_TEXT_REL + ((row[:, None] - row[None, :] + grid - 1) * span
                            + col[:, None] - col[None, :] + grid - 1)
    t = jnp.arange(text_len)
    text = text_rel_buckets(t[:, None] - t[None, :])
    cross = NUM_TEXT_REL + num_image_rel(grid)
    top = jnp.concatenate([image, jnp.full((h * w, text_len), cross, jnp.int32)], axis=1)
    bottom = jnp.concatenate([jnp.full((text_len, h * w), cross, jnp.int32), text], axis=1)
    return jnp.concatenate([top, bottom], axis=0).astype(jnp.int32)


def drop_path_rates(max_rate: float, num_layers: int) -> list[float]:
    """Stochastic-depth rate per layer, linear from 0 to `max_rate` (as OFA's torch.linspace)."""
    if num_layers <= 1:
        return [0.0] * num_layers
    return [max_rate * i / (num_layers - 1) for i in range(num_layers)]


class MultiHeadAttention(nn.Module):
    """Multi-head dot-product attention; softmax in float32.

    `mask` is boolean, broadcastable to [B, H, Tq, Tk], True = attend. `bias` (float32 [H, Tq, Tk'],
    Tk' >= Tk, optional) is added to the logits; key columns beyond Tk are dropped, so a decoder can
    build a step's bias against its whole position range. `causal=True` adds the causal
    mask itself (and, while decoding step by step, masks cache slots after `cache_index`).
    `cross=True` marks encoder-decoder attention (its K/V are cached once while decoding).
    """

    num_heads: int
    causal: bool = False
    cross: bool = False
    head_scale: bool = False
    qk_norm: bool = False  # RMSNorm over head_dim on queries and keys (keys normed before caching)
    out_init: Any = dense_init
    decode: bool = False
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray, kv: jnp.ndarray | None, mask: jnp.ndarray | None = None,
                 cache_index: jnp.ndarray | None = None, bias: jnp.ndarray | None = None
                 ) -> jnp.ndarray:
        d_model = x.shape[-1]
        if d_model % self.num_heads:
            raise ValueError(f"d_model {d_model} not divisible by num_heads {self.num_heads}")
        head_dim = d_model // self.num_heads
        def proj(name: str, t: jnp.ndarray, norm: bool = False) -> jnp.ndarray:
            y = nn.DenseGeneral((self.num_heads, head_dim), kernel_init=dense_init, dtype=self.dtype,
                                param_dtype=self.param_dtype, name=name)(t)
            if norm:
                y = nn.RMSNorm(epsilon=1e-6, dtype=self.dtype, param_dtype=self.param_dtype,
                               name=f"{name}_norm")(y)
            return y

        q = proj("query", x, self.qk_norm) * jnp.asarray(head_dim**-0.5, self.dtype)

        stepping = False  # one-token call that reads/updates the self-attention cache
        if self.cross:
            if self.decode and self.has_variable("cache", "cached_key"):
                k = self.get_variable("cache", "cached_key")
                v = self.get_variable("cache", "cached_value")
            else:
                k, v = proj("key", kv, self.qk_norm), proj("value", kv)
                if self.decode:  # prefill: compute encoder K/V once
                    self.put_variable("cache", "cached_key", k)
                    self.put_variable("cache", "cached_value", v)
        else:
            k, v = proj("key", x, self.qk_norm), proj("value", x)
            if self.decode:
                stepping = self.has_variable("cache", "cached_key")
                ck = self.variable("cache", "cached_key", jnp.zeros, k.shape, k.dtype)
                cv = self.variable("cache", "cached_value", jnp.zeros, v.shape, v.dtype)
                if stepping:
                    if x.shape[1] != 1:
                        raise ValueError("cached decoding takes one token per call")
                    idx = jnp.asarray(cache_index, jnp.int32)
                    zero = jnp.zeros((), jnp.int32)
                    k = jax.lax.dynamic_update_slice(ck.value, k, (zero, idx, zero, zero))
                    v = jax.lax.dynamic_update_slice(cv.value, v, (zero, idx, zero, zero))
                    ck.value, cv.value = k, v
                    step_mask = (jnp.arange(k.shape[1]) <= idx)[None, None, None, :]
                    mask = step_mask if mask is None else mask & step_mask

        if self.causal and not stepping:
            causal = jnp.tril(jnp.ones((x.shape[1], k.shape[1]), bool))[None, None]
            mask = causal if mask is None else mask & causal

        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32)
        if bias is not None:
            logits = logits + bias[None, :, :, : k.shape[1]].astype(jnp.float32)
        if mask is not None:
            logits = jnp.where(mask, logits, NEG_INF)
        weights = jax.nn.softmax(logits, axis=-1)
        out = jnp.einsum("bhqk,bkhd->bqhd", weights.astype(self.dtype), v)
        if self.head_scale:
            scale = self.param("head_scale", nn.initializers.ones, (self.num_heads, 1),
                               self.param_dtype)
            out = out * scale.astype(self.dtype)
        return nn.DenseGeneral(d_model, axis=(-2, -1), kernel_init=self.out_init, dtype=self.dtype,
                               param_dtype=self.param_dtype, name="out")(out)


FFN_ACTIVATIONS = {
    "gelu": lambda h: nn.gelu(h, approximate=True),  # tanh form: ~2x cheaper than erf on CPU
    "relu2": lambda h: jnp.square(nn.relu(h)),
}


class FeedForward(nn.Module):
    """Dense -> GELU (tanh approximation; OFA uses the erf form) or squared ReLU -> (NormFormer LN)
    -> Dense."""

    ffn_dim: int
    normformer: bool = False
    activation: str = "gelu"
    out_init: Any = dense_init
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        h = nn.Dense(self.ffn_dim, kernel_init=dense_init, dtype=self.dtype,
                     param_dtype=self.param_dtype, name="wi")(x)
        if self.activation not in FFN_ACTIVATIONS:
            raise ValueError(f"model.ffn_activation {self.activation!r}: expected one of {tuple(FFN_ACTIVATIONS)}")
        h = FFN_ACTIVATIONS[self.activation](h)
        if self.normformer:
            h = layer_norm("hidden_ln", self.dtype, self.param_dtype)(h)
        return nn.Dense(x.shape[-1], kernel_init=self.out_init, dtype=self.dtype,
                        param_dtype=self.param_dtype, name="wo")(h)


def layer_norm(name: str, dtype: Any, param_dtype: Any) -> nn.LayerNorm:
    return nn.LayerNorm(epsilon=1e-5, dtype=dtype, param_dtype=param_dtype, name=name)


class _Block(nn.Module):
    """Shared helpers: residual branch with dropout + drop-path."""

    config: Any
    deterministic: bool = True

    def _dtypes(self) -> tuple[Any, Any]:
        return jnp.dtype(self.config.dtype), jnp.dtype(self.config.param_dtype)

    def _out_init(self) -> Any:
        return nn.initializers.zeros if self.config.get("zero_init_out", False) else dense_init

    def residual(self, x: jnp.ndarray, h: jnp.ndarray, drop_path_rate: Any) -> jnp.ndarray:
        h = nn.Dropout(self.config.dropout)(h, deterministic=self.deterministic)
        if not self.deterministic and not (isinstance(drop_path_rate, (int, float))
                                           and drop_path_rate == 0):
            # Per-example stochastic depth; the rate may be a tracer (scanned layers).
            keep = 1.0 - jnp.asarray(drop_path_rate, jnp.float32)
            shape = (h.shape[0],) + (1,) * (h.ndim - 1)
            alive = jax.random.bernoulli(self.make_rng("dropout"), keep, shape)
            h = jnp.where(alive, h / keep.astype(h.dtype), jnp.zeros_like(h))
        return x + h

    def attention(self, name: str, **kw: Any) -> MultiHeadAttention:
        c = self.config
        dtype, param_dtype = self._dtypes()
        return MultiHeadAttention(num_heads=c.num_heads, head_scale=c.normformer,
                                  qk_norm=c.get("qk_norm", False), out_init=self._out_init(), dtype=dtype,
                                  param_dtype=param_dtype, name=name, **kw)

    def attn_sublayer(self, name: str, x: jnp.ndarray, kv: jnp.ndarray | None,
                      mask: jnp.ndarray | None, rate: Any, cache_index: Any = None,
                      bias: jnp.ndarray | None = None, **attn_kw: Any) -> jnp.ndarray:
        """x + drop_path(dropout([post-LN](attention(LN(x), kv)))); kv None = self-attention."""
        dtype, param_dtype = self._dtypes()
        h = layer_norm(f"{name}_ln", dtype, param_dtype)(x)
        h = self.attention(name, **attn_kw)(h, kv, mask, cache_index, bias)
        if self.config.normformer:
            h = layer_norm(f"{name}_post_ln", dtype, param_dtype)(h)
        return self.residual(x, h, rate)

    def rel_pos_bias(self, index: jnp.ndarray | None, image_grid: int = 0
                     ) -> jnp.ndarray | None:
        """float32 [H, Tq, Tk] from this layer's zero-initialised relative-position tables (OFA's
        per-layer rel_pos_table_list), or None when `index` is None (config.rel_pos_bias off).
        `index` rows address [text_rel_pos; image_rel_pos; zero row] (image parts only with
        `image_grid`, the encoder)."""
        if index is None:
            return None
        _, param_dtype = self._dtypes()
        heads = self.config.num_heads
        zeros = nn.initializers.zeros
        tables = [self.param("text_rel_pos", zeros, (NUM_TEXT_REL, heads), param_dtype)]
        if image_grid:
            tables += [self.param("image_rel_pos", zeros, (num_image_rel(image_grid), heads),
                                  param_dtype), jnp.zeros((1, heads), param_dtype)]
        table = jnp.concatenate(tables).astype(jnp.float32)
        return jnp.moveaxis(table[index], -1, 0)

    def ffn_sublayer(self, x: jnp.ndarray, rate: Any) -> jnp.ndarray:
        c = self.config
        dtype, param_dtype = self._dtypes()
        h = layer_norm("ffn_ln", dtype, param_dtype)(x)
        h = FeedForward(c.ffn_dim, normformer=c.normformer, activation=c.get("ffn_activation", "gelu"),
                        out_init=self._out_init(), dtype=dtype, param_dtype=param_dtype, name="ffn")(h)
        return self.residual(x, h, rate)


class EncoderLayer(_Block):
    """Pre-LN self-attention + FFN. Returns (x, None) so it can be nn.scan'ned.

    `rel_index` ([S, S] from `encoder_rel_index`, or None) switches the relative-position bias on;
    `image_grid` sizes its image table.
    """

    image_grid: int = 0

    @nn.compact
    def __call__(self, x: jnp.ndarray, mask: jnp.ndarray, drop_path_rate: Any,
                 rel_index: jnp.ndarray | None = None) -> tuple[jnp.ndarray, None]:
        bias = self.rel_pos_bias(rel_index, self.image_grid)
        x = self.attn_sublayer("self_attn", x, None, mask, drop_path_rate, bias=bias)
        return self.ffn_sublayer(x, drop_path_rate), None


class DecoderLayer(_Block):
    """Pre-LN causal self-attention + cross-attention + FFN. Returns (x, None) for nn.scan.

    `rel_index` ([T, >=T] text buckets of query vs key positions, or None) switches the
    self-attention's relative-position bias on.
    """

    decode: bool = False

    @nn.compact
    def __call__(self, x: jnp.ndarray, enc_out: jnp.ndarray | None, cross_mask: jnp.ndarray,
                 drop_path_rate: Any, cache_index: jnp.ndarray,
                 rel_index: jnp.ndarray | None = None) -> tuple[jnp.ndarray, None]:
        x = self.attn_sublayer("self_attn", x, None, None, drop_path_rate, cache_index,
                               bias=self.rel_pos_bias(rel_index), causal=True,
                               decode=self.decode)
        x = self.attn_sublayer("cross_attn", x, enc_out, cross_mask, drop_path_rate,
                               cross=True, decode=self.decode)
        return self.ffn_sublayer(x, drop_path_rate), None
