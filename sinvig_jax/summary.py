"""Model summary without allocating weights: parameter counts per part and FLOPs per example.

  python -m sinvig_jax.summary --variant huge
  python -m sinvig_jax.summary --config configs/x.py:arg [--config.model.d_model=512 ...]

Parameters come from `jax.eval_shape(init)`. FLOPs come from XLA's cost analysis of the lowered
(not compiled) training computation -- forward + backward of the token cross-entropy w.r.t. all
params -- on abstract inputs of one example (full image, max_enc_text_len encoder text,
max_dec_len decoder tokens unless --enc_len/--dec_len say otherwise). It is counted with
dropout off, remat off and layers unrolled (XLA counts a scanned loop body once), so it is the
model's FLOPs, not including rematerialisation. An analytic matmul/attention count of the
transformer is printed beside it as a cross-check.

Huge vs OFA-huge's published ~930M (measured `--variant huge`: 909.4M total, -2.2%):
- vision 43.2M: ResNet-152 stages 1-3 as OFA (GroupNorm has the same 2 params/channel as BN);
- embeddings 78.6M: token table 59520 x 1280 = 76.2M (OFA's 59457 rounded up) + image projection
  1.3M + absolute position tables 1.1M; OFA additionally has two position q/k projections per stack
  (encoder and decoder, 4 x 1280^2 = 6.6M) that turn positions into attention biases, and
  larger position tables (1026 text + 1765 image bucket rows). Our added-position scheme (see
  models/layers.py) has neither; its optional OFA relative-bias tables (`model.rel_pos_bias=True`,
  per layer, per head) add 1.82M (911.19M total);
- encoder 472.6M (24 layers) and decoder 315.1M (12 layers): same layer shapes as OFA with
  NormFormer.
Huge FLOPs (measured, 512 px, 512 encoder text + 256 decoder tokens): forward 2195 GFLOP,
forward+backward 6577 GFLOP per example; lowering both takes ~20-30 s on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sinvig_jax.models import build_model, dummy_inputs, get_model_config, init_variables
from sinvig_jax.models.encdec import fill_shape_only_markers
from sinvig_jax.models.resnet import resnet_out_channels, resnet_stride

PARTS = ("vision", "embeddings", "encoder", "decoder")


def part_of(path: tuple[str, ...]) -> str:
    """Which summary part a parameter path belongs to."""
    top = path[0]
    if top == "resnet":
        return "vision"
    if top in ("encoder", "decoder"):
        inner = path[1]
        if inner.startswith("layer") or inner == "final_ln":
            return top
    return "embeddings"


def count_params(params: Any) -> dict[str, int]:
    """{part: number of parameters} plus 'total', for real or abstract params."""
    counts = dict.fromkeys(PARTS, 0)
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        keys = tuple(getattr(k, "key", str(k)) for k in path)
        counts[part_of(keys)] += int(np.prod(leaf.shape))
    counts["total"] = sum(counts.values())
    return counts


def training_flops(model_config: Any, enc_len: int, dec_len: int) -> tuple[float, float, float]:
    """(train FLOPs, forward FLOPs, seconds) per example from XLA cost analysis of the lowered
    forward+backward (remat and scan off so the count is neither inflated nor loop-truncated)."""
    cfg = model_config.copy_and_resolve_references()
    cfg.remat, cfg.scan = False, False
    model = build_model(cfg)
    params = jax.eval_shape(lambda r: init_variables(model, r), jax.random.key(0))
    images, enc_tokens, dec_inputs = dummy_inputs(cfg, 1, enc_len, dec_len, abstract=True)

    def forward(variables: Any, images: Any, enc_tokens: Any, dec_inputs: Any) -> jnp.ndarray:
        logits = model.apply(variables, images, enc_tokens, dec_inputs, train=False)
        logp = jax.nn.log_softmax(logits)
        return -jnp.take_along_axis(logp, dec_inputs[..., None], -1).mean()

    t0 = time.time()
    train = jax.jit(jax.grad(forward)).lower(params, images, enc_tokens, dec_inputs)
    fwd = jax.jit(forward).lower(params, images, enc_tokens, dec_inputs)
    flops = lambda lowered: float(lowered.cost_analysis()["flops"])
    return flops(train), flops(fwd), time.time() - t0


def analytic_transformer_flops(c: Any, enc_len: int, dec_len: int) -> float:
    """Forward matmul + attention FLOPs of the transformer (no vision, no elementwise)."""
    d, f = c.d_model, c.ffn_dim
    grid = c.image_size // resnet_stride(c.resnet_stages)
    s = grid * grid + enc_len
    enc = c.enc_layers * (2 * s * (4 * d * d + 2 * d * f) + 4 * s * s * d)
    dec = c.dec_layers * (2 * dec_len * (4 * d * d + 2 * d * f) + 4 * dec_len * dec_len * d
                          + 2 * s * 2 * d * d + 4 * dec_len * s * d)
    image_proj = 2 * grid * grid * d * resnet_out_channels(c.resnet_depth, c.resnet_width,
                                                           c.resnet_stages)
    logits = 2 * dec_len * d * c.vocab_size
    return float(enc + dec + logits + image_proj)


def summarize(model_config: Any, enc_len: int | None = None, dec_len: int | None = None,
              flops: bool = True) -> str:
    """The summary text for one model config."""
    c = model_config
    enc_len = enc_len or c.max_enc_text_len
    dec_len = dec_len or c.max_dec_len
    model = build_model(c)
    variables = jax.eval_shape(lambda r: init_variables(model, r), jax.random.key(0))
    counts = count_params(variables["params"])
    lines = [f"model {c.get('variant', '?')}: d_model {c.d_model}, layers {c.enc_layers}/"
             f"{c.dec_layers}, heads {c.num_heads}, ffn {c.ffn_dim}, ResNet-{c.resnet_depth} "
             f"x{c.resnet_stages} stages (width {c.resnet_width}, {c.norm} norm), "
             f"{c.image_size}px, vocab {c.vocab_size}",
             "parameters:"]
    lines += [f"  {k:<11s}{counts[k] / 1e6:10.2f}M" for k in (*PARTS, "total")]
    if flops:
        train, fwd, secs = training_flops(c, enc_len, dec_len)
        grid = c.image_size // resnet_stride(c.resnet_stages)
        lines += [f"FLOPs per example (enc {grid * grid} image + {enc_len} text tokens, dec "
                  f"{dec_len} tokens; XLA cost analysis of the lowered jit, {secs:.0f}s):",
                  f"  forward      {fwd / 1e9:12.3f} GFLOP",
                  f"  fwd+bwd      {train / 1e9:12.3f} GFLOP  (training; excludes remat)",
                  f"  analytic transformer forward (matmuls+attention): "
                  f"{analytic_transformer_flops(c, enc_len, dec_len) / 1e9:.3f} GFLOP"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--config", help="config spec, e.g. configs/x.py:arg (uses config.model)")
    group.add_argument("--variant", help="a sizes.get_model_config variant, e.g. huge")
    parser.add_argument("--enc_len", type=int, default=None, help="encoder text tokens")
    parser.add_argument("--dec_len", type=int, default=None, help="decoder tokens")
    parser.add_argument("--no_flops", action="store_true", help="parameter counts only")
    args, overrides = parser.parse_known_args(argv)
    if args.config:
        from sinvig_jax.config_lib import load_config  # lazy: only needed for config files

        model_config = load_config(args.config, overrides).model
    else:
        if overrides:
            parser.error(f"unknown arguments {overrides} (overrides need --config)")
        model_config = get_model_config(args.variant)
    fill_shape_only_markers(model_config)  # no tokenizer read here
    print(summarize(model_config, args.enc_len, args.dec_len, flops=not args.no_flops))


if __name__ == "__main__":
    main(sys.argv[1:])
