"""Self-evolution arms side by side: headline metrics per round, and paired differences with standard errors.

  python -m analysis.evolve_arms main=workdirs/evolve_main_s0 no_polish=workdirs/evolve_no_polish_s0 \\
      no_polish=workdirs/evolve_no_polish_s1 HO=workdirs/evolve_HO_s0 [--out docs/results/evolve_arms.md]

Each NAME=WORKDIR is one `python -m sinvig_jax.evolve` run (its report.json and rounds' eval files); a name
given several times is one arm over several seeds (means, and the seeds' range). Paired differences are
over the same games (test split, matched by record): IVG with the model Oracle and with the scripted user,
each round against the arm's R0 and each run's last round against the first arm's run of the same seed
(`seed` of its evolve_config.json: the arms of one seed share their R0; the first arm's first run where
no seed matches); the standard error is that of the mean per-game difference.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import sys

HEADLINE = (("val_mt_vg", "val MT-VG"), ("test_mt_vg", "test MT-VG"), ("ivg", "IVG (model Oracle)"),
            ("ivg_user", "IVG (scripted user)"), ("hri", "HRI bench"), ("hri_formal", "HRI formal"))
GAMES = (("ivg", "test.ivg_games.jsonl"), ("ivg_user", "test.ivg_user_games.jsonl"))


def read_games(path: str) -> dict[tuple[str, int], dict]:
    """An evaluate games log (JSONL) as {(record, its n-th game): game}: the key pairs games across runs."""
    rows: dict[tuple[str, int], dict] = {}
    seen: collections.Counter = collections.Counter()
    with open(path, encoding="utf-8") as f:
        for line in f:
            g = json.loads(line)
            seen[g["record"]] += 1
            rows[g["record"], seen[g["record"]]] = g
    return rows


def successes(games: dict[tuple[str, int], dict]) -> dict[tuple[str, int], float]:
    return {k: float(g["success"]) for k, g in games.items()}


def load_run(workdir: str) -> dict:
    with open(os.path.join(workdir, "report.json"), encoding="utf-8") as f:
        report = json.load(f)
    games = {}
    for r in report["rounds"]:
        for key, name in GAMES:
            path = os.path.join(workdir, f"r{r['round']}", "eval", name)
            if os.path.exists(path):
                games[r["round"], key] = successes(read_games(path))
    seed = None
    config = os.path.join(workdir, "evolve_config.json")
    if os.path.exists(config):
        with open(config, encoding="utf-8") as f:
            seed = json.load(f).get("seed")
    return {"rounds": {r["round"]: r for r in report["rounds"]}, "games": games, "workdir": workdir, "seed": seed}


def base_run(first_arm: list[dict], run: dict) -> dict:
    """The first arm's run to pair `run` with: the one of the same seed, else its first."""
    same = [r for r in first_arm if r["seed"] is not None and r["seed"] == run["seed"]]
    return same[0] if same else first_arm[0]


def paired(a: dict, b: dict) -> tuple[float, float, int]:
    """(mean of b - a over the games both have, its standard error, games)."""
    keys = sorted(set(a) & set(b))
    if len(keys) < 2:
        return float("nan"), float("nan"), len(keys)
    d = [b[k] - a[k] for k in keys]
    mean = sum(d) / len(d)
    var = sum((x - mean) ** 2 for x in d) / (len(d) - 1)
    return mean, math.sqrt(var / len(d)), len(d)


def fmt(values: list[float]) -> str:
    """One seed: its value in %; several: mean (min-max)."""
    values = [100 * v for v in values if v is not None]
    if not values:
        return ""
    if len(values) == 1:
        return f"{values[0]:.1f}"
    return f"{sum(values) / len(values):.1f} ({min(values):.1f}-{max(values):.1f})"


def table(arms: dict[str, list[dict]]) -> str:
    lines = ["| arm | seeds | round | " + " | ".join(label for _, label in HEADLINE) + " |",
             "|---|---|---|" + "---|" * len(HEADLINE)]
    for name, runs in arms.items():
        rounds = sorted(set.intersection(*(set(r["rounds"]) for r in runs)))
        for k in rounds:
            cells = [fmt([r["rounds"][k].get(key) for r in runs]) for key, _ in HEADLINE]
            lines.append(f"| {name} | {len(runs)} | R{k} | " + " | ".join(cells) + " |")
    lines += ["", "Paired over the same test games (points, mean difference +- its standard error; games):", "",
              "| arm | seed workdir | difference | IVG (model Oracle) | IVG (scripted user) |", "|---|---|---|---|---|"]
    first_arm = next(iter(arms.values()))
    for name, runs in arms.items():
        for run in runs:
            last = max(run["rounds"])
            rows = [(f"R{k} - R0", 0, run, k) for k in sorted(run["rounds"]) if k > 0]
            first = base_run(first_arm, run)
            if run is not first and last in first["rounds"]:
                rows.append((f"R{last} - {os.path.basename(first['workdir'])} R{last}", last, first, last))
            for label, k0, base, k in rows:
                cells = []
                for key, _ in GAMES:
                    a, b = base["games"].get((k0, key)), run["games"].get((k, key))
                    if a is None or b is None:
                        cells.append("")
                        continue
                    m, se, n = paired(a, b)
                    cells.append(f"{100 * m:+.1f} +- {100 * se:.1f} ({n})")
                lines.append(f"| {name} | {os.path.basename(run['workdir'])} | {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("arms", nargs="+", metavar="NAME=WORKDIR")
    p.add_argument("--out", default="", help="also write the tables to this markdown file")
    a = p.parse_args(sys.argv[1:] if argv is None else argv)
    arms: dict[str, list[dict]] = {}
    for spec in a.arms:
        name, eq, workdir = spec.partition("=")
        if not eq or not name:
            p.error(f"{spec!r}: expected NAME=WORKDIR")
        if not os.path.exists(os.path.join(workdir, "report.json")):
            p.error(f"{workdir}: no report.json (not an evolve workdir, or its first evaluation has not run)")
        arms.setdefault(name, []).append(load_run(workdir))
    text = table(arms)
    print(text)
    if a.out:
        tmp = a.out + ".tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
