"""A Llama-architecture decoder in plain JAX: RMSNorm, RoPE, grouped-query attention, SwiGLU, tied output.

The weights are a pytree of arrays read from a GGUF file (`gguf_loader.load`), so the model is a set of pure
functions of `(params, config, ...)` rather than a Flax module with its own initialiser:

    full_logits = forward(params, cfg, tokens, positions, valid)          # [B, T, V], no cache (tests)
    cache = prefill(params, cfg, tokens, positions, valid, cache_len=S)   # K/V of T tokens in S slots
    logits, cache = decode_step(params, cfg, ids, positions, slot, cache) # one token per row

Layout (chosen for XLA:CPU): matrices are [out, in] as GGUF stores them (XLA:CPU's dot ran ~10% faster
with it than with [in, out] in a decode step on 2 cores); Q, K and V are one fused matrix, gate and up
another. Q and K columns are stored per head in "half-split" order (all even
dims of a head, then all odd ones) so RoPE rotates dim i with dim i + head_dim / 2; GGUF files store them
for llama.cpp's rotation of adjacent pairs (2i, 2i + 1), and the loader reorders them (a permutation of a
head's dims applied to both Q and K leaves q . k unchanged, so this is the same model). The K/V cache holds
one [B, kv_heads, S, head_dim] array per layer, batch leading (as `sinvig_jax.decoding` wants), updated in
place at one slot per step. Rows are left-padded: `valid` marks real tokens, `positions` count real tokens
only, so padding changes nothing but float rounding.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

Params = dict[str, Any]
Cache = dict[str, Any]

# Additive mask value: finite, so a query row with no valid key (a pad slot) gives no NaN.
_MASKED = -1e30


@dataclasses.dataclass(frozen=True)
class LlamaConfig:
    """Hyperparameters of a Llama decoder (GGUF `llama.*` metadata)."""

    vocab_size: int
    d_model: int
    n_layers: int
    n_heads: int
    n_kv_heads: int
    head_dim: int
    ffn_dim: int
    rope_theta: float
    norm_eps: float
    context_length: int

    def __post_init__(self):
        if self.n_heads % self.n_kv_heads:
            raise ValueError(f"{self.n_heads} query heads are not a multiple of {self.n_kv_heads} KV heads")
        if self.head_dim % 2:
            raise ValueError(f"RoPE needs an even head dim, got {self.head_dim}")


def linear(x: jax.Array, w: jax.Array) -> jax.Array:
    """x [..., in] times w [out, in] transposed (GGUF's and XNNPACK's layout of a projection)."""
    return jnp.einsum("...i,oi->...o", x, w)


def rms_norm(x: jax.Array, w: jax.Array, eps: float) -> jax.Array:
    return x * jax.lax.rsqrt(jnp.mean(x * x, axis=-1, keepdims=True) + eps) * w


def rope(x: jax.Array, positions: jax.Array, theta: float) -> jax.Array:
    """Rotary embedding of x [B, T, H, D] (half-split dims) at positions [B, T]."""
    half = x.shape[-1] // 2
    inv_freq = theta ** (-jnp.arange(half, dtype=jnp.float32) * 2.0 / x.shape[-1])
    angle = positions.astype(jnp.float32)[:, :, None, None] * inv_freq  # [B, T, 1, half]
    cos, sin = jnp.cos(angle), jnp.sin(angle)
    x1, x2 = x[..., :half], x[..., half:]
    return jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1)


def _qkv(layer: Params, cfg: LlamaConfig, x: jax.Array, positions: jax.Array):
    """Normed input -> q [B, T, H, D], k and v [B, T, Hkv, D], RoPE applied to q and k."""
    B, T, _ = x.shape
    H, Hkv, D = cfg.n_heads, cfg.n_kv_heads, cfg.head_dim
    qkv = linear(rms_norm(x, layer["attn_norm"], cfg.norm_eps), layer["wqkv"])
    q = qkv[..., : H * D].reshape(B, T, H, D)
    k = qkv[..., H * D : (H + Hkv) * D].reshape(B, T, Hkv, D)
    v = qkv[..., (H + Hkv) * D :].reshape(B, T, Hkv, D)
    return rope(q, positions, cfg.rope_theta), rope(k, positions, cfg.rope_theta), v


def _attend(cfg: LlamaConfig, q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array) -> jax.Array:
    """q [B, T, H, D] over k, v [B, Hkv, S, D] with mask bool [B, T, S] -> [B, T, H * D]."""
    B, T, H, D = q.shape
    Hkv = cfg.n_kv_heads
    q = q.reshape(B, T, Hkv, H // Hkv, D).transpose(0, 2, 3, 1, 4).reshape(B, Hkv, (H // Hkv) * T, D)
    scores = jnp.einsum("bkqd,bksd->bkqs", q, k) * (D**-0.5)  # [B, Hkv, G * T, S]
    scores = scores.reshape(B, Hkv, H // Hkv, T, -1) + jnp.where(mask, 0.0, _MASKED)[:, None, None]
    probs = jax.nn.softmax(scores, axis=-1).reshape(B, Hkv, (H // Hkv) * T, -1)
    out = jnp.einsum("bkqs,bksd->bkqd", probs, v).reshape(B, Hkv, H // Hkv, T, D)
    return out.transpose(0, 3, 1, 2, 4).reshape(B, T, H * D)


def _ffn(layer: Params, cfg: LlamaConfig, x: jax.Array) -> jax.Array:
    gate_up = linear(rms_norm(x, layer["ffn_norm"], cfg.norm_eps), layer["w_gate_up"])
    gate, up = gate_up[..., : cfg.ffn_dim], gate_up[..., cfg.ffn_dim :]
    return linear(jax.nn.silu(gate) * up, layer["w_down"])


def embed(params: Params, tokens: jax.Array) -> jax.Array:
    return jnp.take(params["embed"], tokens, axis=0)


def logits_of(params: Params, cfg: LlamaConfig, x: jax.Array) -> jax.Array:
    """Final norm and output projection (the embedding, transposed, when the file ties them)."""
    x = rms_norm(x, params["final_norm"], cfg.norm_eps)
    return linear(x, params["embed"] if params.get("output") is None else params["output"])


def _heads_first(x: jax.Array) -> jax.Array:
    return x.transpose(0, 2, 1, 3)  # [B, T, Hkv, D] -> [B, Hkv, T, D]


def _self_attention_mask(valid: jax.Array) -> jax.Array:
    T = valid.shape[1]
    causal = jnp.tril(jnp.ones((T, T), bool))
    return causal[None] & valid[:, None, :]


def forward(params: Params, cfg: LlamaConfig, tokens: jax.Array, positions: jax.Array,
            valid: jax.Array) -> jax.Array:
    """Logits [B, T, V] of every position, no cache (the reference the cached path is tested against)."""
    x, _ = _prompt_pass(params, cfg, tokens, positions, valid)
    return logits_of(params, cfg, x)


def _prompt_pass(params: Params, cfg: LlamaConfig, tokens: jax.Array, positions: jax.Array, valid: jax.Array,
                 past: list | None = None):
    """All layers over a whole (left-padded) prompt: final hidden states and each layer's K/V [B, Hkv, T, D].

    `past`: each layer's (K, V) [B, Hkv, C, D] of a prefix that every row attends to in full (a shared
    prompt prefix, `prefill`'s `prefix`); the returned K/V then hold the prefix's slots first (C + T)."""
    mask = _self_attention_mask(valid)
    if past is not None:
        C = past[0][0].shape[2]
        mask = jnp.concatenate([jnp.ones(mask.shape[:2] + (C,), bool), mask], axis=-1)
    x = embed(params, tokens)
    kvs = []
    for i, layer in enumerate(params["layers"]):
        q, k, v = _qkv(layer, cfg, x, positions)
        k, v = _heads_first(k), _heads_first(v)
        if past is not None:
            k, v = jnp.concatenate([past[i][0], k], axis=2), jnp.concatenate([past[i][1], v], axis=2)
        x = x + linear(_attend(cfg, q, k, v, mask), layer["wo"])
        x = x + _ffn(layer, cfg, x)
        kvs.append((k, v))
    return x, kvs


def prefill(params: Params, cfg: LlamaConfig, tokens: jax.Array, positions: jax.Array, valid: jax.Array,
            cache_len: int, prefix: jax.Array | None = None) -> Cache:
    """The K/V cache after T prompt tokens [B, T]: slots 0..T-1 filled, T..cache_len-1 zero.

    `prefix` (int [C]): tokens every row's prompt starts with, computed once (at positions 0..C-1) and
    shared by the rows; the cache then holds them in slots 0..C-1 and `tokens` (the rows' own rest, at
    positions from C on) after them. The final norm and output projection are skipped: the decoder feeds
    the prompt's last token itself.
    """
    past = None
    if prefix is not None:
        C, B = prefix.shape[0], tokens.shape[0]
        _, kvs = _prompt_pass(params, cfg, prefix[None], jnp.arange(C)[None], jnp.ones((1, C), bool))
        past = [(jnp.broadcast_to(k, (B,) + k.shape[1:]), jnp.broadcast_to(v, (B,) + v.shape[1:])) for k, v in kvs]
    T = tokens.shape[1] + (0 if prefix is None else prefix.shape[0])
    if cache_len < T:
        raise ValueError(f"a cache of {cache_len} slots cannot hold {T} prompt tokens")
    _, kvs = _prompt_pass(params, cfg, tokens, positions, valid, past)
    grow = ((0, 0), (0, 0), (0, cache_len - T), (0, 0))
    return {"k": [jnp.pad(k, grow) for k, _ in kvs], "v": [jnp.pad(v, grow) for _, v in kvs]}


def decode_step(params: Params, cfg: LlamaConfig, ids: jax.Array, positions: jax.Array, slot: jax.Array,
                cache: Cache, key_valid: jax.Array) -> tuple[jax.Array, Cache]:
    """One token per row: ids [B] at positions [B], written to cache slot `slot` (the same for every row).

    key_valid bool [B, S] marks the slots each row may attend to (its real prompt tokens and outputs so far,
    this one included). Returns float32 logits [B, V] and the updated cache.
    """
    x = embed(params, ids)[:, None, :]
    pos = positions[:, None]
    mask = key_valid[:, None, :]
    new_k, new_v = [], []
    for layer, k_cache, v_cache in zip(params["layers"], cache["k"], cache["v"], strict=True):
        q, k, v = _qkv(layer, cfg, x, pos)
        k_cache = jax.lax.dynamic_update_slice_in_dim(k_cache, _heads_first(k).astype(k_cache.dtype), slot, axis=2)
        v_cache = jax.lax.dynamic_update_slice_in_dim(v_cache, _heads_first(v).astype(v_cache.dtype), slot, axis=2)
        x = x + linear(_attend(cfg, q, k_cache, v_cache, mask), layer["wo"])
        x = x + _ffn(layer, cfg, x)
        new_k.append(k_cache)
        new_v.append(v_cache)
    logits = logits_of(params, cfg, x[:, 0])
    return logits.astype(jnp.float32), {**cache, "k": new_k, "v": new_v}
