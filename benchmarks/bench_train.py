"""Train-step throughput, compile time and model FLOPs utilisation (MFU) for a config on this machine.

  python -m benchmarks.bench_train --config configs/tabletop_tiny.py [--batch 32] [--steps 20]
  python -m benchmarks.bench_train --enc_len 48 --dec_len 8 --vs "train.region_cells=0" --vs "model.dropout=0.0"
  python -m benchmarks.bench_train --config configs/ofa_tiny.py --vs "model.conv_impl=lax" --steps 200 --curve 20

--vs adds arms (space-separated config overrides on top of the command line's, and XLA options for that
arm's compile alone as xla.xla_NAME=VALUE, e.g. --vs "xla.xla_cpu_use_onednn=true"): each compiles its own
step, and their timed steps interleave (arm 1, arm 2, ..., arm 1, ...), so a machine whose speed drifts
(a shared VM) slows every arm alike; the table then compares like with like.

MFU = (model FLOPs per step from XLA's cost analysis of the compiled train step, per device times the
arm's devices) / step time, divided by the peak measured in the same run: after each round of steps
(every arm's), the best of f32 matmuls (n x n @ n x n, n = 1024 and 2048, jitted, timed after warm-up;
FLOPs = 2 n^3) on the same devices, and of those per-round peaks the median (a machine whose speed
drifts moves the peak with the steps). "MFU at base's FLOPs" counts every arm's step at the first arm's
FLOPs per example (an implementation choice such as model.conv_impl changes what XLA counts, not the
model's arithmetic), so arms of one model compare on the same work. Synthetic batches of the config's
shapes (no input pipeline). `--curve EVERY` trains each arm on a new synthetic batch every step (batch i
the same for every arm) and prints the arms' losses side by side: whether an implementation choice keeps
the training curve.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from sinvig_jax import config_lib, optim, train
from sinvig_jax.input_pipeline import REGION_WORDS, RELATION_RANKS, image_grid
from sinvig_jax.models import build_model
from sinvig_jax.models.encdec import fill_shape_only_markers


@functools.cache
def _square_matmul(n: int, dtype=jnp.float32):
    """(compiled x @ x, an n x n operand), compiled once per size."""
    a = jnp.ones((n, n), dtype)
    f = jax.jit(lambda x: x @ x)
    f(a).block_until_ready()
    return f, a


def matmul_peak(dtype=jnp.float32, sizes=(512, 1024, 2048), reps=10) -> tuple[float, int]:
    """(the best FLOP/s of `reps` n x n @ n x n over `sizes`, its n)."""
    best, best_n = 0.0, 0
    for n in sizes:
        f, a = _square_matmul(n, dtype)
        t = time.perf_counter()
        for _ in range(reps):
            out = f(a)
        out.block_until_ready()
        flops = 2 * n**3 * reps / (time.perf_counter() - t)
        if flops > best:
            best, best_n = flops, n
    return best, best_n


def synthetic_batch(m, bs: int, enc_len: int, dec_len: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random tokens and images of the config's shapes; region targets with 3-7 objects per image, as in the
    tabletop world."""
    rng = np.random.default_rng(seed)
    V = min(m.vocab_size, 1200)
    batch = {"image": rng.uniform(-1, 1, (bs, m.image_size, m.image_size, 3)).astype(np.float32),
             "enc_tokens": rng.integers(4, V, (bs, enc_len)).astype(np.int32),
             "dec_inputs": rng.integers(4, V, (bs, dec_len)).astype(np.int32),
             "dec_targets": rng.integers(4, V, (bs, dec_len)).astype(np.int32),
             "task_id": np.zeros(bs, np.int32)}
    if m.get("region_heads", False):  # the region heads' targets (input_pipeline.region_targets)
        n = image_grid(m) ** 2
        objects = np.zeros((bs, n), bool)
        for b in range(bs):
            objects[b, rng.choice(n, min(n, int(rng.integers(3, 8))), replace=False)] = True
        words = rng.integers(4, V, (bs, n, REGION_WORDS))
        batch["region_words"] = np.where(objects[..., None], words, 0).astype(np.int32)
        batch["region_bins"] = np.where(objects[..., None], rng.integers(0, 1000, (bs, n, 4)), -1).astype(np.int32)
        batch["target_cell"] = rng.integers(0, n, bs).astype(np.int32)
        if m.get("candidate_head", False):  # 1 / 0 = still a candidate or not, -1 = no object in the cell
            batch["region_cands"] = np.where(objects, rng.integers(0, 2, (bs, n)), -1).astype(np.int32)
        if m.get("relation_head", False):  # ranks 0-3 and the labels it is nearest to (relation_targets)
            batch["region_rank"] = np.where(objects[..., None], rng.integers(0, RELATION_RANKS, (bs, n, 2)),
                                            -1).astype(np.int32)
            batch["region_near"] = np.where(objects[..., None], rng.integers(4, V, (bs, n, REGION_WORDS)),
                                            0).astype(np.int32)
    return batch


def build_arm(config, bs: int, enc_len: int, dec_len: int, compiler_options: dict | None = None) -> dict:
    """One compiled train step with its state and batch, compile seconds and XLA's FLOPs per step.
    `compiler_options`: XLA debug options for this compile only (e.g. {'xla_cpu_use_onednn': True})."""
    m = config.model
    fill_shape_only_markers(m)  # random token batches (profile_step.py builds its arm here too)
    model = build_model(m)
    tx, schedule = optim.make_optimizer(config.optim, 1000)
    # the arm's mesh (config.mesh) over the first data x fsdp devices (all of them for a -1 axis), so
    # arms with another device count compare in one process (e.g. --vs "mesh.data=1" beside 2 devices)
    data, fsdp = int(config.mesh.data), int(config.mesh.fsdp)
    n = data * fsdp if data > 0 and fsdp > 0 else jax.device_count()
    mesh = train.make_mesh(config.mesh, jax.devices()[:n])
    init_fn = functools.partial(train.init_state, model, tx, config)
    shardings = train.state_shardings(jax.eval_shape(init_fn, jax.random.key(0)), mesh)
    state = jax.jit(init_fn, out_shardings=shardings)(jax.random.key(0))
    bsharding, replicated = train.batch_sharding(mesh), NamedSharding(mesh, P())
    # the trainer's program: the schedule's numbers are inputs of the step (optim.hparams)
    hp = jax.device_put(optim.hparams(config.optim, 1000), replicated)
    step = jax.jit(train.make_train_step(model, tx, schedule, config),
                   in_shardings=(shardings, bsharding, replicated), out_shardings=(shardings, None), donate_argnums=0)
    batch = jax.device_put(synthetic_batch(m, bs, enc_len, dec_len), bsharding)
    t = time.perf_counter()
    compiled = step.lower(state, batch, hp).compile(compiler_options=compiler_options or None)
    compile_s = time.perf_counter() - t
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    state, metrics = compiled(state, batch, hp)  # warm-up
    jax.block_until_ready(metrics["loss"])
    loops = uncounted_loop_flops(config, state.params)
    return {"step": compiled, "state": state, "batch": batch, "compile_s": compile_s, "devices": mesh.size, "hp": hp,
            "flops": float(cost.get("flops", float("nan"))) * mesh.size + loops, "loop_flops": loops, "times": [],
            "loss": float(metrics["loss"]), "losses": [], "model": m, "bsharding": bsharding}


def uncounted_loop_flops(config, params) -> float:
    """The FLOPs of a step that XLA's cost analysis leaves out: it counts a while loop's body once,
    whatever its trip count, and Muon's Newton-Schulz iterations are such a loop (optax's `fori_loop`;
    5 iterations counted as 1, about 2.1 of the tabletop step's 14.4 GFLOP). The body's count is the
    optimizer update's at 1 iteration less its count at 0, each compiled alone on the params' shapes."""
    c = config.optim
    steps = int(c.get("muon_ns_steps", 5))
    if c.name != "muon" or steps <= 1:
        return 0.0
    shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params)

    def count(ns: int) -> float:
        o = ml_collections.ConfigDict(c.to_dict())
        o.muon_ns_steps = ns
        tx, _ = optim.make_optimizer(o, 1000)
        cost = jax.jit(tx.update).lower(shapes, jax.eval_shape(tx.init, shapes), shapes).compile().cost_analysis()
        return float((cost[0] if isinstance(cost, list) else cost).get("flops", 0.0))

    return (steps - 1) * (count(1) - count(0))


def step_parser(doc: str) -> argparse.ArgumentParser:
    """The arguments of one compiled train step of a config (profile_step.py, dot_bound.py)."""
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/tabletop_tiny.py")
    p.add_argument("--batch", type=int, default=None, help="default: config.data.batch_size")
    p.add_argument("--enc_len", type=int, default=None, help="encoder text width; default model.max_enc_text_len")
    p.add_argument("--dec_len", type=int, default=None, help="decoder width; default model.max_dec_len")
    return p


def arm_from_cli(p: argparse.ArgumentParser, argv=None) -> tuple[argparse.Namespace, list[str], dict]:
    """(parsed args, the --config.k=v overrides, build_arm's arm) for a `step_parser` parser."""
    rest, overrides = config_lib.split_config_args(sys.argv[1:] if argv is None else argv)
    a = p.parse_args(rest)
    config = config_lib.config_from_cli(a.config, overrides)
    m = config.model
    return a, overrides, build_arm(config, a.batch or config.data.batch_size, a.enc_len or m.max_enc_text_len,
                                   a.dec_len or m.max_dec_len)


def xla_option(kv: str) -> tuple[str, bool | int | str]:
    """'xla_cpu_use_onednn=true' -> ('xla_cpu_use_onednn', True): an XLA option of one --vs arm."""
    key, eq, text = kv.partition("=")
    if not eq or not key.startswith("xla_"):
        raise SystemExit(f"--vs: {kv!r} is not an XLA option (xla.xla_NAME=VALUE)")
    if text.lower() in ("true", "false"):
        return key, text.lower() == "true"
    return key, int(text) if text.lstrip("-").isdigit() else text


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = step_parser(__doc__)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--vs", action="append", default=[], metavar="OVERRIDES",
                   help="another arm: 'k=v k2=v2' config overrides (repeatable); steps interleave across arms")
    p.add_argument("--curve", type=int, default=0, metavar="EVERY",
                   help="a training curve instead of one batch: step i trains on synthetic batch i (the same for "
                        "every arm); prints each arm's loss every EVERY steps and its largest difference from the "
                        "first arm's over all --steps")
    rest, overrides = config_lib.split_config_args(argv)
    a = p.parse_args(rest)
    arms = {"base" + (" " + " ".join(o.removeprefix("--config.") for o in overrides) if overrides else ""): overrides}
    xla_options = {}
    for spec in a.vs:
        arms[spec] = overrides + [f"--config.{kv}" for kv in spec.split() if not kv.startswith("xla.")]
        xla_options[spec] = dict(xla_option(kv.removeprefix("xla.")) for kv in spec.split() if kv.startswith("xla."))
    built = {}
    for name, ov in arms.items():
        config = config_lib.config_from_cli(a.config, ov)
        m = config.model
        bs = a.batch or config.data.batch_size
        enc_len, dec_len = a.enc_len or m.max_enc_text_len, a.dec_len or m.max_dec_len
        if not (0 < enc_len <= m.max_enc_text_len and 0 < dec_len <= m.max_dec_len):
            p.error(f"--enc_len / --dec_len must be in [1, {m.max_enc_text_len}] / [1, {m.max_dec_len}]")
        built[name] = build_arm(config, bs, enc_len, dec_len, xla_options.get(name))
    peaks = []
    for i in range(a.steps):
        for arm in built.values():
            batch = arm["batch"]
            if a.curve:  # batch i of the curve, for every arm alike (outside the timed step)
                shape = (batch["image"].shape[0], batch["enc_tokens"].shape[1], batch["dec_inputs"].shape[1])
                batch = jax.device_put(synthetic_batch(arm["model"], *shape, seed=i + 1), arm["bsharding"])
            t = time.perf_counter()
            arm["state"], metrics = arm["step"](arm["state"], batch, arm["hp"])
            jax.block_until_ready(metrics["loss"])
            arm["times"].append(time.perf_counter() - t)
            arm["losses"].append(float(metrics["loss"]))
        peaks.append(matmul_peak(sizes=(1024, 2048), reps=3))  # the peak of this round, beside its steps
        if a.curve and (i % a.curve == 0 or i == a.steps - 1):  # as it goes: a long curve cut short keeps its part
            print(f"# step {i + 1}: " + ", ".join(f"{name} {arm['losses'][-1]:.6f} ({arm['times'][-1]:.2f} s)"
                                                  for name, arm in built.items()), flush=True)
    peak, n = sorted(peaks)[len(peaks) // 2]  # the median round's
    print("| arm | device | batch | enc / dec | step ms (median) | examples/s | compile s | GFLOP/example | "
          "achieved GFLOP/s | f32 matmul peak GFLOP/s | MFU | MFU at base's FLOPs | first loss |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    base = next(iter(built.values()))
    base_per_example = base["flops"] / base["batch"]["image"].shape[0]
    for name, arm in built.items():
        step_s = float(np.median(arm["times"]))
        achieved = arm["flops"] / step_s
        bs = arm["batch"]["image"].shape[0]
        print(f"| {name} | {jax.devices()[0].device_kind} x{arm['devices']} | {bs} | "
              f"{arm['batch']['enc_tokens'].shape[1]} / {arm['batch']['dec_inputs'].shape[1]} | "
              f"{step_s * 1e3:.1f} | {bs / step_s:.1f} | {arm['compile_s']:.1f} | {arm['flops'] / bs / 1e9:.3f} | "
              f"{achieved / 1e9:.1f} | {peak / 1e9:.1f} (n={n}) | {100 * achieved / peak:.1f}% | "
              f"{100 * base_per_example * bs / step_s / peak:.1f}% | {arm['loss']:.6f} |")
    print(f"config {a.config}; GLIBC_TUNABLES={os.environ.get('GLIBC_TUNABLES', '')!r}")
    loops = {name: arm["loop_flops"] for name, arm in built.items() if arm["loop_flops"]}
    if loops:
        print("FLOPs include the loop iterations that XLA's count leaves out (Muon's Newton-Schulz, "
              "uncounted_loop_flops): " + ", ".join(f"{k} {v / 1e9:.2f} GFLOP a step" for k, v in loops.items()))
    print("FLOPs from XLA's cost analysis of the compiled step (fwd+bwd); the peak is the median over the "
          "rounds of steps of each round's best jitted f32 n x n matmul (measured after the round; rounds' "
          f"best {max(peaks)[0] / 1e9:.1f}, worst {min(peaks)[0] / 1e9:.1f} GFLOP/s); first loss = the warm-up step's")
    if a.curve:
        ref = np.asarray(base["losses"])
        print("\n| step | " + " | ".join(built) + " |\n|---|" + "---|" * len(built))
        for i in list(range(0, a.steps, a.curve)) + ([a.steps - 1] if (a.steps - 1) % a.curve else []):
            print(f"| {i + 1} | " + " | ".join(f"{arm['losses'][i]:.6f}" for arm in built.values()) + " |")
        for name, arm in built.items():
            diff = np.abs(np.asarray(arm["losses"]) - ref)
            print(f"{name}: largest |loss - first arm's| over {a.steps} steps {diff.max():.2e} "
                  f"(relative {(diff / np.abs(ref)).max():.2e}), at step {int(diff.argmax()) + 1}")
    return 0


if __name__ == "__main__":
    from sinvig_jax.malloc import reexec_with_tunables

    reexec_with_tunables()  # as the trainer does; SINVIG_SYSTEM_MALLOC=1 measures without (malloc.py)
    raise SystemExit(main())
