"""Forward + backward time of the ResNet backbone and of its parts (stems, residual blocks) on this machine.

  python -m benchmarks.bench_resnet [--batch 32] [--image_size 96] [--width 16] [--reps 5]

Each part is a jitted `grad` of mean(output ** 2) on random inputs of the shape it sees inside a
depth-18, 3-stage ResNet (the `tabletop_tiny` backbone at the given size and width), timed after a
warm-up call; the table gives the best of 3 rounds of `--reps` calls, in ms per call.
"""

from __future__ import annotations

import argparse
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from sinvig_jax.models.resnet import BasicBlock, ResNet, norm_layer


class _Stem(nn.Module):
    """The conv stem of `ResNet` cut after its conv + norm (pool=False) or whole (pool=True)."""

    width: int
    pool: bool

    @nn.compact
    def __call__(self, x):
        x = nn.Conv(self.width, (7, 7), (2, 2), padding=[(3, 3), (3, 3)], use_bias=False)(x)
        x = nn.relu(norm_layer("group", "norm", x, train=True, dtype=jnp.float32, param_dtype=jnp.float32))
        return nn.max_pool(x, (3, 3), strides=(2, 2), padding=[(1, 1), (1, 1)]) if self.pool else x


class _PatchStem(nn.Module):
    """The patch stem of `ResNet`: its 4x4/4 conv + norm."""

    width: int

    @nn.compact
    def __call__(self, x):
        x = nn.Conv(self.width, (4, 4), (4, 4), padding="VALID", use_bias=False)(x)
        return nn.relu(norm_layer("group", "norm", x, train=True, dtype=jnp.float32, param_dtype=jnp.float32))


def time_grad(module: nn.Module, x: jnp.ndarray, reps: int, **kw) -> float:
    params = module.init(jax.random.key(0), x[:2], **kw)
    grad = jax.jit(jax.grad(lambda p, x: (module.apply(p, x, **kw) ** 2).mean()))
    jax.block_until_ready(grad(params, x))
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        for _ in range(reps):
            out = grad(params, x)
        jax.block_until_ready(out)
        best = min(best, (time.perf_counter() - t) / reps * 1000)
    return best


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--image_size", type=int, default=96)
    p.add_argument("--width", type=int, default=16)
    p.add_argument("--reps", type=int, default=5)
    a = p.parse_args(argv)
    rng = np.random.default_rng(0)
    rand = lambda *shape: jnp.asarray(rng.uniform(-1, 1, (a.batch, *shape)), jnp.float32)  # noqa: E731
    s, w = a.image_size, a.width
    images = rand(s, s, 3)
    parts = [
        ("whole ResNet, conv stem", ResNet(18, w, 3), images, {"train": True}),
        ("whole ResNet, patch stem", ResNet(18, w, 3, stem="patch"), images, {"train": True}),
        ("conv stem: conv + norm", _Stem(w, pool=False), images, {}),
        ("conv stem: conv + norm + max pool", _Stem(w, pool=True), images, {}),
        ("patch stem: conv + norm", _PatchStem(w), images, {}),
    ]
    rows = [(name, time_grad(module, x, a.reps, **kw)) for name, module, x, kw in parts]
    for stage in range(3):
        side, ch = s // 4 // 2**stage, w * 2**stage
        rows.append((f"stage {stage + 1} block ({side}x{side}x{ch})",
                     time_grad(BasicBlock(ch), rand(side, side, ch), a.reps, train=True)))
    print(f"| part (batch {a.batch}, {s} px, width {w}, {jax.devices()[0].platform}) | fwd+bwd ms |")
    print("|---|---|")
    for name, ms in rows:
        print(f"| {name} | {ms:.1f} |")
    return 0


if __name__ == "__main__":
    from sinvig_jax.malloc import reexec_with_tunables

    reexec_with_tunables()  # as the trainer does; SINVIG_SYSTEM_MALLOC=1 measures without (malloc.py)
    raise SystemExit(main())
