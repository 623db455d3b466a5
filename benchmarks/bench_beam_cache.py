"""What re-gathering the encoder-side cache costs beam search, at a chosen model shape, without a model.

  python -m benchmarks.bench_beam_cache                                  # sinvig_huge decoder shapes
  python -m benchmarks.bench_beam_cache --layers 2 --heads 4 --head_dim 32 --src 112   # tabletop_tiny

`decoding.beam_search` over a cache shaped like the model's (per decoder layer: self-attention K/V
[B*K, max_len, H, Dh] and cross-attention K/V [B*K, S, H, Dh], plus the encoder mask) with a
callback that reads one element of every leaf and writes the self-attention K/V at the step (so
nothing is dead code) and returns fixed random logits over --vocab. Timed twice, jitted, after a
warm-up: every leaf gathered by parent beam each step (the old behaviour), and the cross-attention
K/V and mask marked `beam_invariant` (`inference.encoder_side_cache`). The difference is the gather
traffic alone; a real decoder step adds its attention and FFN work on top. Prints a markdown row.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from sinvig_jax import decoding
from sinvig_jax.inference import encoder_side_cache


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--beam", type=int, default=5)
    p.add_argument("--layers", type=int, default=12)
    p.add_argument("--heads", type=int, default=16)
    p.add_argument("--head_dim", type=int, default=80)
    p.add_argument("--src", type=int, default=1024 + 64, help="encoder length: image tokens + text")
    p.add_argument("--max_len", type=int, default=24)
    p.add_argument("--vocab", type=int, default=2048, help="logit width (small: the gather is what is timed)")
    p.add_argument("--reps", type=int, default=5)
    a = p.parse_args(argv)
    B, L = a.batch, a.max_len
    shape = lambda n: (B, n, a.heads, a.head_dim)  # noqa: E731
    cache = {"decoder": {"enc_mask": jnp.ones((B, a.src), bool), "position": jnp.array(0, jnp.int32)}}
    for i in range(a.layers):
        cache["decoder"][f"layer_{i}"] = {
            "cross_attn": {"cached_key": jnp.ones(shape(a.src)), "cached_value": jnp.ones(shape(a.src))},
            "self_attn": {"cached_key": jnp.zeros(shape(L + 1)), "cached_value": jnp.zeros(shape(L + 1))}}
    logits = jax.random.normal(jax.random.key(0), (a.vocab,))

    def fn(ids, c, step):
        d = dict(c["decoder"])
        touch = sum(leaf.reshape(leaf.shape[0], -1)[:, 0].astype(jnp.float32)
                    for leaf in jax.tree.leaves(c) if jnp.ndim(leaf))
        for i in range(a.layers):
            sa = dict(d[f"layer_{i}"]["self_attn"])
            sa["cached_key"] = sa["cached_key"].at[:, step].set(ids[:, :1, None].astype(jnp.float32))
            d[f"layer_{i}"] = {**d[f"layer_{i}"], "self_attn": sa}
        d["position"] = c["decoder"]["position"] + 1
        out = logits[None] + 1e-3 * touch[:, None] + 1e-3 * ids.astype(jnp.float32)
        return out, {"decoder": d}

    median_s = {}
    for name, inv in (("gather every leaf", None), ("encoder side invariant", encoder_side_cache)):
        run = jax.jit(lambda c, inv=inv: decoding.beam_search(fn, c, batch_size=B, beam_size=a.beam, max_len=L,
                                                               length_penalty=0.0, beam_invariant=inv))
        jax.block_until_ready(run(cache))
        times = []
        for _ in range(a.reps):
            t = time.perf_counter()
            jax.block_until_ready(run(cache))
            times.append(time.perf_counter() - t)
        median_s[name] = sorted(times)[len(times) // 2]
    cross_mb = a.layers * 2 * B * a.beam * a.src * a.heads * a.head_dim * 4 / 2**20
    print(f"| {jax.devices()[0].platform} | batch {B} beam {a.beam}, {a.layers} layers, S {a.src}, "
          f"H {a.heads} x {a.head_dim}, {L} steps | cross K/V {cross_mb:.0f} MiB | "
          f"{1e3 * median_s['gather every leaf']:.1f} ms | {1e3 * median_s['encoder side invariant']:.1f} ms |")


if __name__ == "__main__":
    main()
