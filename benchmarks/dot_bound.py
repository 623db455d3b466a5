"""How fast a train step's own matrix products run on this machine, one by one: the MFU a step could reach
if everything but its dots took no time.

  python -m benchmarks.dot_bound --config configs/tabletop_tiny.py --enc_len 48 --dec_len 8
  python -m benchmarks.dot_bound --config configs/ofa_tiny.py

Compiles the step as bench_train.py does, reads every `dot` of the optimised HLO (the ResNet's
convolutions too under model.conv_impl='dot'; XLA:CPU's own convolutions are listed apart), and times each
distinct (shapes, dimension numbers) alone as a jitted lax.dot_general on random operands, best of
`--reps`. The square f32 matmul peak (bench_train.matmul_peak) is measured in the same run. A dot inside a
loop (model.scan) counts once per call site, so use it on unscanned configs.
"""

from __future__ import annotations

import collections
import re
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.bench_train import arm_from_cli, matmul_peak, step_parser

_SHAPE = re.compile(r"^(\w+)\[([\d,]*)\]")


def _dims(text: str, key: str) -> tuple[int, ...]:
    m = re.search(key + r"=\{([\d,]*)\}", text)
    return tuple(int(d) for d in m.group(1).split(",") if d) if m else ()


def step_dots(hlo: str) -> tuple[list[dict], int]:
    """([{lhs, rhs, dims, flops}] for every dot of an optimised HLO module, the number of XLA convolutions)."""
    shapes, dots, convs = {}, [], 0
    for line in hlo.splitlines():
        m = re.match(r"\s*(?:ROOT\s+)?%([\w.\-]+) = (\w+\[[\d,]*\])", line)
        if not m:
            continue
        name, shape = m.groups()
        shapes[name] = shape
        rest = line[m.end():]
        if " convolution(" in rest:
            convs += 1
        op = re.match(r"\{[\d,]*\} dot\(%([\w.\-]+), %([\w.\-]+)\)", rest.strip())
        if not op:
            continue
        lhs, rhs = (tuple(int(d) for d in _SHAPE.match(shapes[o]).group(2).split(",") if d) for o in op.groups())
        dims = ((_dims(rest, "lhs_contracting_dims"), _dims(rest, "rhs_contracting_dims")),
                (_dims(rest, "lhs_batch_dims"), _dims(rest, "rhs_batch_dims")))
        out = tuple(int(d) for d in _SHAPE.match(shape).group(2).split(",") if d)
        contracted = int(np.prod([lhs[d] for d in dims[0][0]]))
        dots.append({"lhs": lhs, "rhs": rhs, "dims": dims, "flops": 2 * int(np.prod(out)) * contracted})
    return dots, convs


def time_dot(lhs: tuple, rhs: tuple, dims, reps: int) -> float:
    """Seconds of one jitted lax.dot_general of random f32 operands of these shapes, best of `reps`."""
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.standard_normal(lhs, np.float32))
    b = jnp.asarray(rng.standard_normal(rhs, np.float32))
    f = jax.jit(lambda a, b: jax.lax.dot_general(a, b, dims))
    f(a, b).block_until_ready()
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        f(a, b).block_until_ready()
        best = min(best, time.perf_counter() - t)
    return best


def main(argv=None) -> int:
    p = step_parser(__doc__)
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--steps", type=int, default=3, help="timed steps of the whole train step (median)")
    p.add_argument("--top", type=int, default=12)
    a, overrides, arm = arm_from_cli(p, argv)
    dots, convs = step_dots(arm["step"].as_text())
    times = []
    for _ in range(a.steps):
        t = time.perf_counter()
        arm["state"], metrics = arm["step"](arm["state"], arm["batch"], arm["hp"])
        jax.block_until_ready(metrics["loss"])
        times.append(time.perf_counter() - t)
    step_s = float(np.median(times))
    groups = collections.Counter((d["lhs"], d["rhs"], d["dims"], d["flops"]) for d in dots)
    rows = [(count * time_dot(lhs, rhs, dims, a.reps), count, flops, lhs, rhs, dims)
            for (lhs, rhs, dims, flops), count in groups.items()]
    peak, n = matmul_peak(sizes=(1024, 2048), reps=5)
    dot_s, dot_flops = sum(r[0] for r in rows), sum(r[1] * r[2] for r in rows)
    print(f"| {len(dots)} dots ({len(groups)} distinct) | ms, alone | GFLOP | GFLOP/s | % of peak |")
    print("|---|---|---|---|---|")
    for s, count, flops, lhs, rhs, dims in sorted(rows, reverse=True)[:a.top]:
        print(f"| {count} x {lhs} . {rhs} contracting {dims[0][0]}/{dims[0][1]} | {1e3 * s:.1f} | "
              f"{count * flops / 1e9:.2f} | {count * flops / s / 1e9:.1f} | {100 * count * flops / s / peak:.0f}% |")
    step_flops = arm["flops"] - arm["loop_flops"]  # as its dots are listed: a while loop's body once
    print(f"\nconfig {a.config} {' '.join(overrides)}; batch {arm['batch']['image'].shape[0]}, "
          f"{arm['batch']['enc_tokens'].shape[1]} / {arm['batch']['dec_inputs'].shape[1]}; XLA convolutions "
          f"left in the step: {convs}")
    print(f"step: {1e3 * step_s:.1f} ms, {step_flops / 1e9:.2f} GFLOP (XLA's count: a loop's body once), MFU "
          f"{100 * step_flops / step_s / peak:.1f}% of the f32 matmul peak {peak / 1e9:.1f} GFLOP/s (n={n})")
    print(f"its dots alone: {dot_flops / 1e9:.2f} GFLOP ({100 * dot_flops / step_flops:.0f}% of the step's) in "
          f"{1e3 * dot_s:.1f} ms at their shapes, {dot_flops / dot_s / 1e9:.1f} GFLOP/s = "
          f"{100 * dot_flops / dot_s / peak:.0f}% of the peak; the step's MFU if the rest took no time: "
          f"{100 * step_flops / dot_s / peak:.1f}%")
    return 0


if __name__ == "__main__":
    from sinvig_jax.malloc import reexec_with_tunables

    reexec_with_tunables()
    raise SystemExit(main())
