"""Where a train step's time goes: per-op times from a `jax.profiler` trace, grouped by the HLO op names.

  python -m benchmarks.profile_step --enc_len 48 --dec_len 8 [--steps 5] [--config.k=v ...]

Builds the step as bench_train.py does (synthetic batch of the config's shapes), traces `--steps` steps
with a perfetto trace, maps each XLA thunk event to its instruction's `op_name` metadata in the compiled
HLO, and prints milliseconds per step by op class and the largest groups (model scope, forward or
backward). The profiler adds ~10% to the step.

Op classes: 'convolutions' (the ResNet's convolutions, also when computed as dots: model.conv_impl),
'dots' (every other matrix product: attention, FFNs, projections, logits), 'normalisation' (LayerNorm,
BatchNorm / GroupNorm, RMSNorm, forward and backward), 'dropout' (masks and their random bits), 'other
elementwise + losses' (the rest of the gradient's computation: activations, softmax, losses, residual
adds), 'optimizer' (everything outside the gradient: the update, clipping, the finite checks, metrics).
Thunks whose instruction has no op_name (copies, some fused layouts) are listed apart, with the largest.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import tempfile

import jax

from benchmarks.bench_train import arm_from_cli, step_parser

CATEGORIES = ("convolutions", "dots", "normalisation", "dropout", "other elementwise + losses", "optimizer")


def category(op: str) -> str:
    """The op class (one of CATEGORIES) of an HLO op_name."""
    if "Dropout" in op or "threefry" in op or "bernoulli" in op:
        return "dropout"
    if "jvp(" not in op:  # outside value_and_grad: the optimizer's update and the step's bookkeeping
        return "optimizer"
    if "dot_general" in op or "conv_general_dilated" in op:
        return "convolutions" if "/resnet/" in op else "dots"
    if "_ln" in op or "norm" in op.lower():
        return "normalisation"
    return "other elementwise + losses"


def op_names(hlo: str) -> dict[str, str]:
    """{instruction name: op_name} of a compiled module's text. An instruction without an op_name of its
    own (XLA made it: a layout change, a dot's operand in another order) takes that of the last
    instruction with one inside the computation it calls, else that of its first user with one (a copy
    is charged to the op that reads it)."""
    meta, calls, comp_op, comp, users = {}, {}, {}, None, {}
    for line in hlo.splitlines():
        head = re.match(r"\s*(?:ENTRY\s+)?%?([\w.\-]+) .*\{\s*$", line)
        if head and " = " not in line:
            comp = head.group(1)
            continue
        mm = re.match(r"\s*(?:ROOT\s+)?%?([\w.\-]+) = (.*)", line)
        if not mm:
            continue
        name, rest = mm.groups()
        args = re.match(r"[^(]*\(([^)]*)\)", rest)
        for operand in re.findall(r"%([\w.\-]+)", args.group(1) if args else ""):
            users.setdefault(operand, []).append(name)
        op = re.search(r'op_name="([^"]*)"', rest)
        if op:
            meta[name] = op.group(1)
            if comp is not None:
                comp_op[comp] = op.group(1)
        else:
            called = re.search(r"calls=%?([\w.\-]+)", rest)
            if called:
                calls[name] = called.group(1)
    for name, comp in calls.items():
        if comp in comp_op:
            meta[name] = comp_op[comp]
    for name, used_by in users.items():
        if name not in meta:
            op = next((meta[u] for u in used_by if u in meta), None)
            if op is not None:
                meta[name] = op
    return meta


def scope(op: str, depth: int = 3) -> str:
    """'fwd|bwd: <the op's module path to `depth` parts, layers merged>' for an HLO op_name."""
    direction = "bwd" if "transpose(" in op else "fwd"
    parts = [p for p in op.split("/")[1:] if not p.startswith(("jit(", "jvp(", "transpose(")) and "locals" not in p]
    return f"{direction}: " + re.sub(r"layer_\d+", "layer_*", "/".join(parts[:depth]))


def main(argv=None) -> int:
    p = step_parser(__doc__)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--top", type=int, default=15)
    p.add_argument("--depth", type=int, default=3, help="module-path parts per scope (deeper: finer groups)")
    p.add_argument("--per_class", type=int, default=0, help="also the N largest scopes of each op class")
    p.add_argument("--ops", default="", metavar="SUBSTRING",
                   help="also the largest single ops whose op_name contains SUBSTRING (e.g. 'stage1_block3')")
    a, _, arm = arm_from_cli(p, argv)
    meta = op_names(arm["step"].as_text())
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            for _ in range(a.steps):
                arm["state"], metrics = arm["step"](arm["state"], arm["batch"], arm["hp"])
                jax.block_until_ready(metrics["loss"])
        events = json.load(gzip.open(glob.glob(os.path.join(d, "**", "*.json.gz"), recursive=True)[0]))
    events = events["traceEvents"] if isinstance(events, dict) else events
    by_cat, by_scope, unmapped = collections.Counter(), collections.Counter(), collections.Counter()
    by_cat_scope, by_op = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") != "X":
            continue
        op = meta.get(e["name"])
        if op is None:
            if not e["name"].startswith(("$", "Thunk", "Pjit", "DevicePut")):
                unmapped[re.sub(r"[.\d]+$", "", e["name"])] += e.get("dur", 0)
            continue
        by_cat[category(op)] += e.get("dur", 0)
        by_scope[scope(op, a.depth)] += e.get("dur", 0)
        by_cat_scope[category(op), scope(op, a.depth)] += e.get("dur", 0)
        if a.ops and a.ops in op:
            by_op[category(op), scope(op, 99)] += e.get("dur", 0)
    per_step = 1e3 * a.steps  # trace durations are in microseconds
    print("| op class | ms / step |\n|---|---|")
    for k in CATEGORIES:
        print(f"| {k} | {by_cat[k] / per_step:.1f} |")
    print(f"| (thunks without op_name) | {sum(unmapped.values()) / per_step:.1f} |")
    print(f"| total | {(sum(by_cat.values()) + sum(unmapped.values())) / per_step:.1f} |")
    print("\n| thunks without op_name (largest) | ms / step |\n|---|---|")
    for k, v in unmapped.most_common(5):
        print(f"| {k} | {v / per_step:.1f} |")
    print(f"\n| scope (top {a.top}) | ms / step |\n|---|---|")
    for k, v in by_scope.most_common(a.top):
        print(f"| {k} | {v / per_step:.1f} |")
    if a.per_class:
        print(f"\n| op class: scope (top {a.per_class} of each) | ms / step |\n|---|---|")
        for c in CATEGORIES:
            for (_, k), v in sorted(((ck, v) for ck, v in by_cat_scope.items() if ck[0] == c),
                                    key=lambda kv: -kv[1])[:a.per_class]:
                print(f"| {c}: {k} | {v / per_step:.1f} |")
    if a.ops:
        print(f"\n| ops of {a.ops!r} (top {a.top}) | op class | ms / step |\n|---|---|---|")
        for (c, k), v in by_op.most_common(a.top):
            print(f"| {k} | {c} | {v / per_step:.1f} |")
    return 0


if __name__ == "__main__":
    from sinvig_jax.malloc import reexec_with_tunables

    reexec_with_tunables()  # as the trainer does; SINVIG_SYSTEM_MALLOC=1 measures without (malloc.py)
    raise SystemExit(main())
