"""One markdown row per training run for the R0 tables of BENCHMARKS.md, from its workdir.

  python -m analysis.arm_row workdirs/r0_a workdirs/r0_b ...

Reads `metrics.jsonl` (steps, the val curve at the eval steps, median examples/s, compile seconds)
and the results of

  python -m sinvig_jax.evaluate --checkpoint W --data data/tabletop --split test \
      --evals mt_vg,baselines --out W/results_test_vg.json
  python -m sinvig_jax.evaluate --checkpoint W --data data/tabletop --split val \
      --evals mt_vg --out W/results_val_vg.json

(test MT-VG, the request-only baseline, unambiguous requests, the test by deciding clue, test without
held-out parts, and val + test together). A missing results file leaves its columns as "-".
"""

import argparse
import json
import os
import statistics

CLUES = ("order", "near", "side", "colour")
HEADER = ("| run | steps | val (300) at the eval steps / end | test MT-VG | request only | unambiguous requests | "
          "test by deciding clue: " + " / ".join(CLUES) + " | test without held-out parts | val + test | "
          "examples/s (median); compile_s |")


def load(path: str) -> dict | None:
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)["sections"]


def pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def row(workdir: str) -> str:
    path = os.path.join(workdir, "metrics.jsonl")
    if not os.path.exists(path):
        raise SystemExit(f"{workdir}: no metrics.jsonl (not a training workdir?)")
    rows = [json.loads(line) for line in open(path) if line.strip()]
    steps = max((r["step"] for r in rows if "loss" in r), default=0)
    curve = [f"{r['val/guesser_success']:.3f}".lstrip("0") for r in rows if "val/guesser_success" in r]
    speeds = [r["examples_per_s"] for r in rows if r.get("examples_per_s")]
    compiles = [r["compile_s"] for r in rows if "compile_s" in r]
    speed = f"{statistics.median(speeds):.1f}" if speeds else "-"
    speed += f"; {compiles[-1]:.1f} s" if compiles else ""

    test = load(os.path.join(workdir, "results_test_vg.json")) or {}
    val = load(os.path.join(workdir, "results_val_vg.json")) or {}
    vg, base = test.get("mt_vg"), (test.get("baselines") or {}).get("no_dialogue")
    cells = [pct(vg and vg["success_rate"]), pct(base and base["success_rate"])]
    by = (vg or {}).get("by_clue") or {}

    def group(kind: str, name: str, with_n: bool = True) -> str:
        g = by.get(kind, {}).get(name)
        return "-" if g is None else pct(g["success_rate"]) + (f" ({g['n']})" if with_n else "")

    cells.append(group("initial_candidates", "1"))
    cells.append(" / ".join(group("deciding_clue", c, with_n=False) for c in CLUES))
    cells.append(group("held_out", "none"))
    vv = val.get("mt_vg")
    if vg and vv:  # pooled over the two held-out splits' dialogues
        n = vg["n"] + vv["n"]
        cells.append(f"{100 * (vg['success_rate'] * vg['n'] + vv['success_rate'] * vv['n']) / n:.1f}")
    else:
        cells.append("-")
    name = os.path.basename(os.path.normpath(workdir))
    return f"| `{name}` | {steps} | {' / '.join(curve) or '-'} | " + " | ".join(cells) + f" | {speed} |"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("workdirs", nargs="+")
    a = p.parse_args()
    print(HEADER)
    print("|" + "---|" * HEADER.count(" | ") + "---|")
    for w in a.workdirs:
        print(row(w))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
