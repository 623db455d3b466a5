"""Local LLM backend throughput: generated tokens/s at batch 1 and at the polishing batch sizes, one process.

  python -m benchmarks.bench_llm                                   # SmolLM2-135M, batches 1,8,16,32
  python -m benchmarks.bench_llm --batches 1,32,64 --prompt_tokens 400 --new_tokens 160
  python -m benchmarks.bench_llm --spec local:/path/to/model.gguf --json out.json

Each row is a batch of distinct ChatML prompts of exactly --prompt_tokens tokens (a user message cut to
length), decoded greedily for exactly --new_tokens tokens (EOS ignored, so every batch size does the same
work per row). Every shape is run once untimed first (compiles), then --reps times; the fastest run is
reported. "tok/s" counts generated tokens over the whole call (prefill + decode); "decode tok/s" over the
decode loop alone; "prefill" is the one batched pass over the prompts, "per step" the decode loop's time
per generated token position; "CPU s" is the process's CPU time for the call (both cores), a figure that
other jobs on a shared machine disturb less than wall time. The header gives the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax

from sinvig_jax import llm as llm_lib

_TEXT = ("The robot sees a table with a red cup, a blue bowl, two green bottles and a small yellow box near the "
         "left edge. A person asks for the cup, the robot asks which one, the person answers the red one on the "
         "left, behind the bowl. ")


def prompts(llm, n: int, length: int, template: int = 0) -> list[list[int]]:
    """n distinct ChatML prompts (default system turn, one user turn, the assistant header) of `length` ids;
    with `template`, their user turns start with the same `template` ids (a polishing prompt's fixed text)."""
    tok = llm.tokenizer
    system = tok.render_chat([{"role": "system", "content": tok.default_system}])[:-len(tok.encode("assistant\n")) - 1]
    head = [*system, tok.im_start, *tok.encode("user\n")]
    tail = [tok.im_end, *tok.encode("\n"), tok.im_start, *tok.encode("assistant\n")]
    room = length - len(head) - len(tail)
    if room < 1:
        raise ValueError(f"--prompt_tokens must exceed the {len(head) + len(tail)} ids of the ChatML frame")
    if template >= room:
        raise ValueError(f"--template_tokens must be under the {room} ids of the user turn")
    fixed = tok.encode("Rewrite the line below in other words. " + _TEXT * (template // 20 + 2))[:template]
    out = []
    for i in range(n):
        body = tok.encode(f"Dialogue {i}: " + _TEXT * (room // 20 + 2))[:room - template]
        out.append(head + fixed + body + tail)
    return out


def roofline(llm, batches: list[int], reps: int = 5) -> dict:
    """What this machine allows a decode step, measured here: the weights' read time (a batch-1 step
    reads every weight once) and the matmul rate at each batch's row count on the model's own FFN and
    output projection shapes. A b-row step needs at least max(weights / bandwidth, b x FLOPs per
    token / rate), so decode tok/s at b over batch 1 is at most step(1) / (b x FLOPs per token / rate(b))."""
    import jax.numpy as jnp
    import numpy as np

    cfg, params = llm.config, llm._params
    leaves = jax.tree.leaves(params)
    n_params = sum(int(np.prod(x.shape)) for x in leaves)
    weight_bytes = sum(x.size * x.dtype.itemsize for x in leaves)
    flops_token = 2 * (n_params - cfg.vocab_size * cfg.d_model * (params.get("output") is not None))  # matmul params

    def best_of(f, *args):
        jax.block_until_ready(f(*args))
        times = []
        for _ in range(reps):
            t = time.perf_counter()
            jax.block_until_ready(f(*args))
            times.append(time.perf_counter() - t)
        return min(times)

    read = jax.jit(lambda ws: sum(jnp.sum(w) for w in ws))
    read_s = best_of(read, leaves)
    layer = params["layers"][0] if isinstance(params.get("layers"), list) else None
    shapes = [tuple(w.shape) for w in ([layer["w_gate_up"], layer["w_down"]] if layer else [])] + [
        tuple(params["embed"].shape)]
    rates = {}
    for b in batches:
        flops, secs = 0.0, 0.0
        for out_dim, in_dim in shapes:  # one [b, in] x [in, out] product per projection shape, summed
            x = jnp.ones((b, in_dim), jnp.float32)
            w = jnp.ones((out_dim, in_dim), jnp.float32)
            secs += best_of(jax.jit(lambda x, w: jnp.einsum("bi,oi->bo", x, w)), x, w)
            flops += 2 * b * in_dim * out_dim
        rates[b] = flops / secs
    return {"params": n_params, "weight_bytes": weight_bytes, "flops_per_token": flops_token,
            "weights_read_s": read_s, "bandwidth_gb_s": weight_bytes / read_s / 1e9,
            "matmul_gflop_s": {b: r / 1e9 for b, r in rates.items()},
            "step_floor_ms": {b: 1000 * max(read_s, b * flops_token / rates[b]) for b in batches}}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--spec", default="local", help="a local LLM spec (see sinvig_jax.llm)")
    parser.add_argument("--batches", default="1,8,16,32")
    parser.add_argument("--prompt_tokens", type=int, default=150)
    parser.add_argument("--new_tokens", type=int, default=64)
    parser.add_argument("--reps", type=int, default=2)
    parser.add_argument("--max_batch", type=int, default=64)
    parser.add_argument("--template_tokens", type=int, default=0,
                        help="the first N ids of every user turn the same (shared-prefix prefill applies)")
    parser.add_argument("--min_shared_prefix", type=int, default=32,
                        help="the backend's option (0: every prompt prefilled in full)")
    parser.add_argument("--json", default="", help="also write the rows here")
    args = parser.parse_args(argv)

    t0 = time.perf_counter()
    llm = llm_lib.make(args.spec, max_batch=args.max_batch, min_shared_prefix=args.min_shared_prefix)
    load_s = time.perf_counter() - t0
    print(f"# {llm.name} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs ({platform.processor() or '?'}), "
          f"load average {os.getloadavg()[0]:.2f}; model load {load_s:.1f} s")
    print(f"# prompts {args.prompt_tokens} tokens ({args.template_tokens} of them a shared template; "
          f"min_shared_prefix {args.min_shared_prefix}), {args.new_tokens} new tokens, greedy, best of {args.reps}\n")
    print("| batch | call s | CPU s | prefill s | decode s | per step ms | tok/s | decode tok/s | prefill tok/s "
          "| x batch 1 | decode x batch 1 |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    rows, base = [], None
    for b in [int(x) for x in args.batches.split(",")]:
        batch = prompts(llm, b, args.prompt_tokens, args.template_tokens)
        t = time.perf_counter()
        llm.generate(batch, max_tokens=args.new_tokens, stop_at_eos=False)  # compiles this shape
        compile_s = time.perf_counter() - t
        best = None
        for _ in range(args.reps):
            t, c = time.perf_counter(), time.process_time()
            outs = llm.generate(batch, max_tokens=args.new_tokens, stop_at_eos=False)
            wall, cpu = time.perf_counter() - t, time.process_time() - c
            if best is None or wall < best[0]:
                best = (wall, cpu, dict(llm.last_timing))
        wall, cpu, timing = best
        new = sum(len(o) for o in outs)
        assert new == b * args.new_tokens, new
        row = {"batch": b, "call_s": wall, "cpu_s": cpu, "prefill_s": timing["prefill_s"],
               "decode_s": timing["decode_s"],
               "step_ms": 1000 * timing["decode_s"] / args.new_tokens, "tok_s": new / wall,
               "decode_tok_s": new / timing["decode_s"], "prefill_tok_s": b * args.prompt_tokens / timing["prefill_s"],
               "first_call_s": compile_s, "load": os.getloadavg()[0]}
        base = base or row
        row["speedup"] = row["tok_s"] / base["tok_s"]
        row["decode_speedup"] = row["decode_tok_s"] / base["decode_tok_s"]
        rows.append(row)
        print(f"| {b} | {wall:.2f} | {cpu:.2f} | {row['prefill_s']:.2f} | {row['decode_s']:.2f} | "
              f"{row['step_ms']:.0f} | "
              f"{row['tok_s']:.1f} | {row['decode_tok_s']:.1f} | {row['prefill_tok_s']:.0f} | {row['speedup']:.1f} | "
              f"{row['decode_speedup']:.1f} |", flush=True)
    bound = roofline(llm, [r["batch"] for r in rows])
    print(f"\n# roofline: {bound['params'] / 1e6:.1f}M parameters, {bound['weight_bytes'] / 1e6:.0f} MB read in "
          f"{1000 * bound['weights_read_s']:.1f} ms ({bound['bandwidth_gb_s']:.1f} GB/s), "
          f"{bound['flops_per_token'] / 1e9:.3f} GFLOP per token in matmuls")
    print("\n| batch | matmul GFLOP/s at its rows | step floor ms | per step ms (measured) | decode x batch 1 "
          "(measured) | at most (measured batch-1 step / floor) |")
    print("|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        b = r["batch"]
        r["step_floor_ms"], r["matmul_gflop_s"] = bound["step_floor_ms"][b], bound["matmul_gflop_s"][b]
        r["decode_speedup_bound"] = b * rows[0]["step_ms"] / r["step_floor_ms"]
        print(f"| {b} | {r['matmul_gflop_s']:.1f} | {r['step_floor_ms']:.1f} | {r['step_ms']:.1f} | "
              f"{r['decode_speedup']:.1f} | {r['decode_speedup_bound']:.1f} |")
    print(f"\n# load average at the end {os.getloadavg()[0]:.2f}")
    if args.json:
        with open(args.json + ".tmp", "w") as f:
            json.dump({"llm": llm.name, "args": vars(args), "rows": rows, "roofline": bound}, f, indent=1)
        os.replace(args.json + ".tmp", args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
