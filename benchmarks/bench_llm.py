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
    print(f"\n# load average at the end {os.getloadavg()[0]:.2f}")
    if args.json:
        with open(args.json + ".tmp", "w") as f:
            json.dump({"llm": llm.name, "args": vars(args), "rows": rows}, f, indent=1)
        os.replace(args.json + ".tmp", args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
