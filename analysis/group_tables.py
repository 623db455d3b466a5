"""The command line and the printed table that the per-checkpoint group probes share (answer_kinds.py,
contrast_pairs.py): several checkpoints, the dialogues of some splits, one markdown row per group of
dialogues and one column per checkpoint."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence


def arguments(doc: str) -> argparse.ArgumentParser:
    """checkpoints..., --data, --splits, --max_records, --batch_size, --out."""
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--data", default=None, help="dataset dir (default: each checkpoint config's data.dir)")
    p.add_argument("--splits", default="val,test")
    p.add_argument("--max_records", type=int, default=None, help="the first N dialogues of each split")
    p.add_argument("--batch_size", type=int, default=64)
    p.add_argument("--out", default=None)
    return p


def report(res: dict[str, dict], keys: Sequence[str], *, title: str, first: str,
           cell: Callable[[dict], str], out: str | None = None) -> None:
    """Prints `title` and a markdown table: a row per group in `keys` (headed `first`), a column per
    checkpoint of `res` ({checkpoint: {"step", "groups": {group: numbers}}}), `cell(numbers)` in each
    ("-" for a group a checkpoint lacks); writes `res` as JSON to `out` if given."""
    print(title + "\n")
    print(f"| {first} | " + " | ".join(f"{c} (step {r['step']})" for c, r in res.items()) + " |")
    print("|---" * (len(res) + 1) + "|")
    for k in keys:
        cells = ["-" if r["groups"].get(k) is None else cell(r["groups"][k]) for r in res.values()]
        print(f"| {k} | " + " | ".join(cells) + " |")
    if out:
        with open(out, "w") as f:
            json.dump(res, f, indent=1)
