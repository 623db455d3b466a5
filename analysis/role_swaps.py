"""Which role of a later round moves IVG: games of every role assignment in one `evaluate --crossval`
run, side by side, each against a reference assignment over the same games.

  python -m sinvig_jax.evaluate --checkpoint R2 --data data/tabletop --split test --evals ivg --seed 2 \\
      --crossval "q=R0,g=R0,o=R0;q=R2,g=R0,o=R0;q=R0,g=R2,o=R0;q=R0,g=R0,o=R2;..." --out roles.json
  python -m analysis.role_swaps roles.json --name R0=workdirs/tabletop_r0 --name R2=workdirs/evolve_x/r2/train

Rows: the run's own assignment (`--checkpoint` in every role) and each `--crossval` entry, with the
checkpoint of each role (Questioner, which also decides when to stop; Guesser; Oracle) by `--name`, the
success rate, questions a game, and the paired difference against the `--base` row (default: the first
crossval entry) with its standard error, over the games both played (matched by record).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from analysis.evolve_arms import paired, read_games, successes

ROLES = ("questioner", "guesser", "oracle")


def load(path: str) -> tuple[list[dict], bool]:
    """([{'roles': {role: checkpoint path}, 'games': {key: game}}], whether the first row is the run's own
    assignment, not a crossval entry)."""
    with open(path, encoding="utf-8") as f:
        result = json.load(f)
    stem = os.path.splitext(path)[0]
    out = []
    own = "ivg" in result.get("sections", {})
    if own:
        out.append({"roles": {r: result["roles"][r]["path"] for r in ROLES},
                    "games": read_games(f"{stem}.ivg_games.jsonl")})
    for i, e in enumerate(result.get("crossval", {}).get("entries", [])):
        if e.get("ivg") is None:
            raise ValueError(f"{path}: crossval entry {i} has no IVG result ({e.get('unavailable')})")
        out.append({"roles": {r: e["roles"][r]["path"] for r in ROLES},
                    "games": read_games(f"{stem}.crossval{i}.ivg_games.jsonl")})
    if not out:
        raise ValueError(f"{path} holds no IVG games (run evaluate with --evals ivg and/or --crossval)")
    return out, own


def table(rows: list[dict], names: dict[str, str], base: int) -> str:
    def short(path: str) -> str:
        norm = os.path.normpath(path)
        return next((n for n, p in names.items() if os.path.normpath(p) == norm), path)

    wins = [successes(r["games"]) for r in rows]
    lines = ["| Questioner | Guesser | Oracle | IVG | questions a game | against the base row |",
             "|---|---|---|---|---|---|"]
    for i, r in enumerate(rows):
        sr = 100 * sum(wins[i].values()) / len(wins[i])
        turns = sum(int(x["num_turns"]) for x in r["games"].values()) / len(r["games"])
        if i == base:
            diff = "(base)"
        else:
            m, se, n = paired(wins[base], wins[i])
            diff = f"{100 * m:+.1f} +- {100 * se:.1f} ({n} games)"
        lines.append(f"| {short(r['roles']['questioner'])} | {short(r['roles']['guesser'])} | "
                     f"{short(r['roles']['oracle'])} | {sr:.1f} | {turns:.2f} | {diff} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("result", help="evaluate's --out JSON (its games files beside it)")
    p.add_argument("--name", action="append", default=[], metavar="NAME=DIR", help="a checkpoint's short name")
    p.add_argument("--base", type=int, default=None,
                   help="the row the others are paired against (default: the first crossval entry)")
    args = p.parse_args(argv)
    names = {}
    for item in args.name:
        name, eq, path = item.partition("=")
        if not eq or not name or not path:
            p.error(f"--name {item!r}: want NAME=DIR")
        names[name] = path
    try:
        rows, own = load(args.result)
    except (OSError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    base = args.base if args.base is not None else (1 if own and len(rows) > 1 else 0)
    if not 0 <= base < len(rows):
        print(f"error: --base {base}: the run has {len(rows)} rows", file=sys.stderr)
        return 2
    print(table(rows, names, base))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
