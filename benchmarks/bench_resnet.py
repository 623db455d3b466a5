"""Forward + backward time of the ResNet backbone and of its parts (stem, one residual block per stage).

  python -m benchmarks.bench_resnet [--batch 32] [--image_size 96] [--width 16] [--reps 5]
  python -m benchmarks.bench_resnet --depth 50 --width 64 --image_size 128 --norm batch --stem conv \
      --conv_impl lax,dot --reps 2

Each part is a jitted `grad` of mean(output ** 2) over its parameters on random inputs of the shape it
sees inside a `--depth`, `--stages` ResNet (default: the `tabletop_tiny` backbone, depth 18, 3 stages),
timed after a warm-up call. `--conv_impl` takes several of models/resnet.py's CONV_IMPLS: each part is
compiled once per implementation and their calls interleave (impl 1, impl 2, ..., impl 1, ...), so a
machine whose speed drifts slows every column alike; the table gives the best of 3 rounds of `--reps`
calls, in ms per call, with GFLOP/s from XLA's cost analysis, and the f32 matmul peak measured after them.
The conv stem's max pool is timed both ways (models/resnet.max_pool against nn.max_pool).
"""

from __future__ import annotations

import argparse
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.bench_train import matmul_peak
from sinvig_jax.models.resnet import (
    CONV_IMPLS,
    RESNET_SPECS,
    BasicBlock,
    BottleneckBlock,
    ResNet,
    conv_layer,
    max_pool,
    norm_layer,
)


class _Stem(nn.Module):
    """The stem of `ResNet`: its conv + norm, and for the 'conv' stem the max pool: `pool` 'taps' (as
    `ResNet`: models/resnet.max_pool), 'reduce_window' (nn.max_pool, XLA's reduce-window) or '' (none)."""

    width: int
    stem: str
    norm: str
    conv_impl: str
    pool: str = ""

    @nn.compact
    def __call__(self, x, *, train: bool = True):
        k, s, pad = (4, 4, 0) if self.stem == "patch" else (7, 2, 3)
        x = conv_layer(self.conv_impl, self.width, k, s, pad, dtype=jnp.float32, param_dtype=jnp.float32,
                       name="stem_conv")(x)
        x = nn.relu(norm_layer(self.norm, "stem_norm", x, train=train, dtype=jnp.float32, param_dtype=jnp.float32))
        if self.pool == "reduce_window":
            return nn.max_pool(x, (3, 3), strides=(2, 2), padding=[(1, 1), (1, 1)])
        return max_pool(x, 3, 2, 1) if self.pool == "taps" else x


def grad_fn(module: nn.Module, x: jnp.ndarray, **kw):
    """(jitted grad of mean(module(x) ** 2) over the params, its variables, XLA's FLOPs per call)."""
    variables = module.init(jax.random.key(0), x[:2], **kw)
    stats = variables.get("batch_stats")

    def loss(params, x):
        if stats is None:
            return (module.apply({"params": params}, x, **kw) ** 2).mean()
        out, _ = module.apply({"params": params, "batch_stats": stats}, x, mutable=["batch_stats"], **kw)
        return (out ** 2).mean()

    grad = jax.jit(jax.grad(loss))
    compiled = grad.lower(variables["params"], x).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    jax.block_until_ready(compiled(variables["params"], x))
    return compiled, variables["params"], float(cost.get("flops", float("nan")))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--image_size", type=int, default=96)
    p.add_argument("--width", type=int, default=16)
    p.add_argument("--depth", type=int, default=18, choices=sorted(RESNET_SPECS))
    p.add_argument("--stages", type=int, default=3)
    p.add_argument("--norm", default="group", help="group | batch | frozen_batch")
    p.add_argument("--stem", default="both", help="conv | patch | both (the whole backbone with each)")
    p.add_argument("--conv_impl", default="lax", help=f"comma-separated, of {CONV_IMPLS}")
    p.add_argument("--reps", type=int, default=5)
    a = p.parse_args(argv)
    impls = a.conv_impl.split(",")
    if any(i not in CONV_IMPLS for i in impls):
        p.error(f"--conv_impl {a.conv_impl!r}: each must be one of {CONV_IMPLS}")
    stems = ("conv", "patch") if a.stem == "both" else (a.stem,)
    rng = np.random.default_rng(0)
    rand = lambda *shape: jnp.asarray(rng.uniform(-1, 1, (a.batch, *shape)), jnp.float32)  # noqa: E731
    s, w = a.image_size, a.width
    images = rand(s, s, 3)
    kind, _ = RESNET_SPECS[a.depth]
    block_cls, expansion = (BottleneckBlock, 4) if kind == "bottleneck" else (BasicBlock, 1)

    def parts(impl):
        out = [(f"whole ResNet-{a.depth}, {stem} stem", ResNet(a.depth, w, a.stages, norm=a.norm, stem=stem,
                                                              conv_impl=impl), images) for stem in stems]
        for stem in stems:
            out.append((f"{stem} stem: conv + norm", _Stem(w, stem, a.norm, impl), images))
            if stem == "conv":
                out += [(f"conv stem: conv + norm + max pool ({pool})", _Stem(w, stem, a.norm, impl, pool), images)
                        for pool in ("taps", "reduce_window")]
        for stage in range(a.stages):
            side, ch = s // 4 // 2**stage, w * 2**stage
            # a stage's repeated block: its input is the stage's output width
            out.append((f"stage {stage + 1} block ({side}x{side}x{ch * expansion})",
                        block_cls(ch, norm=a.norm, conv_impl=impl), rand(side, side, ch * expansion)))
        return out

    built = {impl: [(name, *grad_fn(module, x, train=True), x) for name, module, x in parts(impl)] for impl in impls}
    best = {impl: [float("inf")] * len(built[impl]) for impl in impls}
    for _ in range(3):
        for i in range(len(built[impls[0]])):
            for impl in impls:
                _, fn, params, _, x = built[impl][i]
                t = time.perf_counter()
                for _ in range(a.reps):
                    out = fn(params, x)
                jax.block_until_ready(out)
                best[impl][i] = min(best[impl][i], (time.perf_counter() - t) / a.reps * 1000)
    print(f"| part (batch {a.batch}, {s} px, width {w}, {a.norm} norm, {jax.devices()[0].platform}) | "
          + " | ".join(f"{impl}: fwd+bwd ms (GFLOP/s)" for impl in impls) + " |")
    print("|---|" + "---|" * len(impls))
    for i, (name, *_rest) in enumerate(built[impls[0]]):
        cells = [f"{best[impl][i]:.1f} ({built[impl][i][3] / best[impl][i] / 1e6:.0f})" for impl in impls]
        print(f"| {name} | " + " | ".join(cells) + " |")
    peak, n = matmul_peak()
    print(f"f32 matmul peak of this run: {peak / 1e9:.1f} GFLOP/s (n={n}); GFLOP/s from XLA's cost analysis")
    return 0


if __name__ == "__main__":
    from sinvig_jax.malloc import reexec_with_tunables

    reexec_with_tunables()  # as the trainer does; SINVIG_SYSTEM_MALLOC=1 measures without (malloc.py)
    raise SystemExit(main())
