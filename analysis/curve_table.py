"""Markdown table of a training run's curve from its metrics.jsonl.

  python -m analysis.curve_table workdirs/tabletop_r0 [--every 250]
  python -m analysis.curve_table workdirs/tabletop_r0 --mean_from 1500 --keys train/region_target_acc

With --mean_from STEP: instead of the table, the mean of each --keys metric over the logged steps >= STEP
and the median logged examples/s of the whole run, and the seconds the run waited on compiles
(`compile_s`, first steps included). The pointer and candidate metrics count only the
logged batches that measured them: the trainer leaves them out of a batch without such labels, and
metrics files written before it did (before 2026-12-17) show those batches as a loss of exactly 0,
which is skipped here.
"""

import argparse
import json
import os
import statistics


def measured(row: dict, key: str) -> bool:
    """False for a pointer / candidate metric of a batch without such labels in an older metrics file
    (its loss logged as exactly 0)."""
    for kind in ("target", "cand"):
        if key.startswith(f"train/region_{kind}_"):
            return row.get(f"train/region_{kind}_loss") != 0.0
    return True


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("workdir")
    p.add_argument("--every", type=int, default=250)
    p.add_argument("--mean_from", type=int, default=None)
    p.add_argument("--keys", default="train/region_target_acc,train/region_cand_acc")
    a = p.parse_args()
    rows = [json.loads(line) for line in open(os.path.join(a.workdir, "metrics.jsonl")) if line.strip()]
    if a.mean_from is not None:
        for key in a.keys.split(","):
            vals = [r[key] for r in rows if key in r and r["step"] >= a.mean_from and measured(r, key)]
            print(f"{key}: mean {statistics.fmean(vals):.3f} over {len(vals)} logged steps >= {a.mean_from}"
                  if vals else f"{key}: not logged at steps >= {a.mean_from}")
        speeds = [r["examples_per_s"] for r in rows if r.get("examples_per_s")]
        print(f"examples/s: median {statistics.median(speeds):.1f} of {len(speeds)} logged windows")
        compiles = [r for r in rows if "compile_s" in r]
        if compiles:  # the trainer's running total: seconds its loop waited on compiles, first steps included
            print(f"compile_s: {compiles[-1]['compile_s']:.1f} over {compiles[-1]['compiled_shapes']:.0f} batch shapes")
        return 0
    t0 = rows[0]["time"]
    train = {r["step"]: r for r in rows if "loss" in r}
    val = {r["step"]: r for r in rows if "val/guesser_success" in r}
    cols = ["val/guesser_success", "val/guesser_mean_iou", "val/questioner_token_acc",
            "val/oracle_answer_token_acc", "val/stop_token_acc"]
    print("| step | wall min | train loss | train acc | examples/s | " + " | ".join(c[4:] for c in cols) + " |")
    print("|" + "---|" * (5 + len(cols)))
    for s in sorted(train):
        if s % a.every and s not in val and s != max(train):
            continue
        r, v = train[s], val.get(s, {})
        cells = [f"{v[c]:.3f}" if c in v else "" for c in cols]
        print(f"| {s} | {(r['time'] - t0) / 60:.1f} | {r['loss']:.3f} | {r['accuracy']:.3f} | "
              f"{r.get('examples_per_s', float('nan')):.0f} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
