"""Where a train step's time goes: per-op times from a `jax.profiler` trace, grouped by the HLO op names.

  python -m benchmarks.profile_step --enc_len 48 --dec_len 8 [--steps 5] [--config.k=v ...]

Builds the step as bench_train.py does (synthetic batch of the config's shapes), traces `--steps` steps
with a perfetto trace, maps each XLA thunk event to its instruction's `op_name` metadata in the compiled
HLO, and prints milliseconds per step by category (matmul/conv, norms, dropout, other) and the largest
groups (model scope, forward or backward). The profiler adds ~10% to the step.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile

import jax

from benchmarks.bench_train import build_arm
from sinvig_jax import config_lib


def category(op: str) -> str:
    if "Dropout" in op or "threefry" in op or "bernoulli" in op:
        return "dropout"
    if "_ln" in op or "norm" in op.lower():
        return "norms"
    if "dot_general" in op or "conv" in op:
        return "matmul/conv"
    return "other"


def scope(op: str, depth: int = 3) -> str:
    """'fwd|bwd: <the op's module path to `depth` parts, layers merged>' for an HLO op_name."""
    direction = "bwd" if "transpose(" in op else "fwd"
    parts = [p for p in op.split("/")[1:] if not p.startswith(("jit(", "jvp(", "transpose(")) and "locals" not in p]
    return f"{direction}: " + re.sub(r"layer_\d+", "layer_*", "/".join(parts[:depth]))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/tabletop_tiny.py")
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--enc_len", type=int, default=None)
    p.add_argument("--dec_len", type=int, default=None)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--top", type=int, default=15)
    p.add_argument("--depth", type=int, default=3, help="module-path parts per scope (deeper: finer groups)")
    rest, overrides = config_lib.split_config_args(sys.argv[1:] if argv is None else argv)
    a = p.parse_args(rest)
    config = config_lib.config_from_cli(a.config, overrides)
    m = config.model
    arm = build_arm(config, a.batch or config.data.batch_size, a.enc_len or m.max_enc_text_len,
                    a.dec_len or m.max_dec_len)
    meta = {}
    for line in arm["step"].as_text().splitlines():
        mm = re.match(r"\s*%?([\w.\-]+) = .*?op_name=\"([^\"]*)\"", line)
        if mm:
            meta[mm.group(1)] = mm.group(2)
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            for _ in range(a.steps):
                arm["state"], metrics = arm["step"](arm["state"], arm["batch"], arm["hp"])
                jax.block_until_ready(metrics["loss"])
        events = json.load(gzip.open(glob.glob(os.path.join(d, "**", "*.json.gz"), recursive=True)[0]))
    events = events["traceEvents"] if isinstance(events, dict) else events
    by_cat, by_scope = collections.Counter(), collections.Counter()
    unmapped = 0.0
    for e in events:
        if e.get("ph") != "X":
            continue
        op = meta.get(e["name"])
        if op is None:
            if not e["name"].startswith(("$", "Thunk", "Pjit", "DevicePut")):
                unmapped += e.get("dur", 0)
            continue
        by_cat[category(op)] += e.get("dur", 0)
        by_scope[scope(op, a.depth)] += e.get("dur", 0)
    per_step = 1e3 * a.steps  # trace durations are in microseconds
    print("| category | ms / step |\n|---|---|")
    for k, v in by_cat.most_common():
        print(f"| {k} | {v / per_step:.1f} |")
    print(f"| (thunks without op_name) | {unmapped / per_step:.1f} |")
    print(f"\n| scope (top {a.top}) | ms / step |\n|---|---|")
    for k, v in by_scope.most_common(a.top):
        print(f"| {k} | {v / per_step:.1f} |")
    return 0


if __name__ == "__main__":
    from sinvig_jax.malloc import reexec_with_tunables

    reexec_with_tunables()  # as the trainer does; SINVIG_SYSTEM_MALLOC=1 measures without (malloc.py)
    raise SystemExit(main())
