"""Train-step throughput, compile time and model FLOPs utilisation (MFU) for a config on this machine.

  python benchmarks/bench_train.py --config configs/tabletop_tiny.py [--batch 32] [--steps 20]

MFU = (model FLOPs per step from XLA's cost analysis of the compiled train step) / step time, divided by
the peak measured in the same run: the best of several f32 matmuls (n x n @ n x n, jitted, timed after
warm-up; FLOPs = 2 n^3) on the same devices. Synthetic batches of the config's shapes (no input pipeline).
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from sinvig_jax import config_lib, optim, train
from sinvig_jax.input_pipeline import REGION_WORDS, image_grid
from sinvig_jax.models import build_model


def matmul_peak(dtype=jnp.float32, sizes=(512, 1024, 2048), reps=10) -> tuple[float, int]:
    best, best_n = 0.0, 0
    for n in sizes:
        a = jnp.ones((n, n), dtype)
        f = jax.jit(lambda x: x @ x)
        f(a).block_until_ready()
        t = time.perf_counter()
        for _ in range(reps):
            out = f(a)
        out.block_until_ready()
        flops = 2 * n**3 * reps / (time.perf_counter() - t)
        if flops > best:
            best, best_n = flops, n
    return best, best_n


def main(argv=None) -> int:
    argv, overrides = config_lib.split_config_args(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/tabletop_tiny.py")
    p.add_argument("--batch", type=int, default=None, help="default: config.data.batch_size")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--enc_len", type=int, default=None,
                   help="encoder text width (a length bucket); default model.max_enc_text_len")
    p.add_argument("--dec_len", type=int, default=None, help="decoder width; default model.max_dec_len")
    a = p.parse_args(argv)
    config = config_lib.config_from_cli(a.config, overrides)
    m = config.model
    bs = a.batch or config.data.batch_size
    enc_len, dec_len = a.enc_len or m.max_enc_text_len, a.dec_len or m.max_dec_len
    if not (0 < enc_len <= m.max_enc_text_len and 0 < dec_len <= m.max_dec_len):
        p.error(f"--enc_len / --dec_len must be in [1, {m.max_enc_text_len}] / [1, {m.max_dec_len}]")
    model = build_model(m)
    tx, schedule = optim.make_optimizer(config.optim, 1000)
    state = train.init_state(model, tx, config, jax.random.key(0))
    step = jax.jit(train.make_train_step(model, tx, schedule, config), donate_argnums=0)
    rng = np.random.default_rng(0)
    V = min(m.vocab_size, 1200)
    batch = {"image": rng.uniform(-1, 1, (bs, m.image_size, m.image_size, 3)).astype(np.float32),
             "enc_tokens": rng.integers(4, V, (bs, enc_len)).astype(np.int32),
             "dec_inputs": rng.integers(4, V, (bs, dec_len)).astype(np.int32),
             "dec_targets": rng.integers(4, V, (bs, dec_len)).astype(np.int32),
             "task_id": np.zeros(bs, np.int32)}
    if m.get("region_heads", False):  # the region heads' targets (input_pipeline.region_targets)
        n = image_grid(m) ** 2
        objects = rng.random((bs, n)) < 0.3
        words = rng.integers(4, V, (bs, n, REGION_WORDS))
        batch["region_words"] = np.where(objects[..., None], words, 0).astype(np.int32)
        batch["region_bins"] = np.where(objects[..., None], rng.integers(0, 1000, (bs, n, 4)), -1).astype(np.int32)
        batch["target_cell"] = rng.integers(0, n, bs).astype(np.int32)
        if m.get("candidate_head", False):  # 1 / 0 = still a candidate or not, -1 = no object in the cell
            batch["region_cands"] = np.where(objects, rng.integers(0, 2, (bs, n)), -1).astype(np.int32)
    t = time.perf_counter()
    compiled = step.lower(state, batch).compile()
    compile_s = time.perf_counter() - t
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    flops = float(cost.get("flops", float("nan")))
    state, metrics = compiled(state, batch)
    jax.block_until_ready(metrics["loss"])
    times = []
    for _ in range(a.steps):
        t = time.perf_counter()
        state, metrics = compiled(state, batch)
        jax.block_until_ready(metrics["loss"])
        times.append(time.perf_counter() - t)
    step_s = float(np.median(times))
    peak, n = matmul_peak()
    achieved = flops / step_s
    print(f"| {a.config} enc {enc_len} dec {dec_len} | {jax.devices()[0].device_kind} x{jax.device_count()} | "
          f"{bs} | {step_s * 1e3:.1f} | "
          f"{bs / step_s:.0f} | {compile_s:.1f} | {flops / bs / 1e9:.3f} | {achieved / 1e9:.1f} | "
          f"{peak / 1e9:.1f} (n={n}) | {100 * achieved / peak:.1f}% |")
    print("columns: config | device | batch | step ms (median) | examples/s | compile s | GFLOP/example "
          "(fwd+bwd, XLA cost analysis) | achieved GFLOP/s | measured f32 matmul peak GFLOP/s | MFU")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
