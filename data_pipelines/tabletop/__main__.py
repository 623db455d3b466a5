"""Writes the tabletop world: every split as `DIR/<split>.arrayrecord`, plus `corpus.txt` and `stats.json`.

  python -m data_pipelines.tabletop --out data/tabletop [--seed 0] [--train 4000 --val 300 --refer 8000 ...] [--small]
  python -m data_pipelines.tabletop --out data/tabletop --update   # only what is missing or stale
"""

from __future__ import annotations

import argparse
import json

from data_pipelines.tabletop.config import SPLITS, TWIN_TURNS, WorldConfig
from data_pipelines.tabletop.generate import WorldMismatchError, stale_splits, write_dataset


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m data_pipelines.tabletop", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--small", action="store_true", help="start from WorldConfig.small() (tests, quick looks)")
    p.add_argument("--train", type=int, help="train dialogues")
    p.add_argument("--val", type=int)
    p.add_argument("--test", type=int)
    p.add_argument("--unlabeled", type=int, help="unlabeled images (boxes only)")
    p.add_argument("--hri", type=int, help="examples per hri subset (3 subsets)")
    p.add_argument("--refer", type=int, help="referring requests without dialogue (grounding data)")
    p.add_argument("--image-size", type=int)
    p.add_argument("--refer-selector", type=float, help="share of refer requests that are ordinal / relational")
    p.add_argument("--refer-gesture", type=float, help="share of refer requests that point (a gesture)")
    p.add_argument("--twin-turns", choices=("none", *TWIN_TURNS),
                   help="with train: which turns of its dialogues get a counterfactual twin in twins.arrayrecord "
                        "(WorldConfig.twin_turns, default last)")
    p.add_argument("--splits", default=",".join(SPLITS), help="comma-separated subset of " + ",".join(SPLITS))
    p.add_argument("--update", action="store_true",
                   help="write only those of --splits that are missing from --out or were generated under other "
                        "knobs or sizes (per its stats.json); nothing when it is up to date")
    p.add_argument("--workers", type=int, default=1, help="processes (output is identical for any value)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)

    cfg = WorldConfig.small() if a.small else WorldConfig()
    kw = {"seed": a.seed, "n_train": a.train, "n_val": a.val, "n_test": a.test, "n_unlabeled": a.unlabeled,
          "n_hri_per_subset": a.hri, "n_refer": a.refer, "image_size": a.image_size,
          "p_refer_selector": a.refer_selector, "p_refer_gesture": a.refer_gesture,
          "twin_turns": None if a.twin_turns is None else "" if a.twin_turns == "none" else a.twin_turns}
    try:
        cfg = cfg.replace(**{k: v for k, v in kw.items() if v is not None})
    except ValueError as e:
        p.error(str(e))
    splits = [s for s in a.splits.split(",") if s]
    bad = [s for s in splits if s not in SPLITS]
    if bad:
        p.error(f"unknown split(s) {bad}; expected a subset of {list(SPLITS)}")
    if a.update:
        stale = stale_splits(a.out, cfg)
        splits = [s for s in splits if s in stale]
        if not splits:
            print(f"{a.out} is up to date")
            return {}
        print(f"{a.out}: writing {', '.join(splits)} (missing or generated under other knobs or sizes)")
    try:
        stats = write_dataset(a.out, cfg, splits, workers=a.workers, progress=not a.no_progress)
    except WorldMismatchError as e:
        p.error(str(e))
    summary = {k: v for k, v in stats.items() if k not in ("config", "words_not_in_train", "split_words")}
    summary["splits"] = {s: {k: v for k, v in d.items() if k in ("count", "ambiguity_rate", "mean_turns", "seconds")}
                         for s, d in stats["splits"].items()}
    print(json.dumps(summary, indent=1))
    return stats


if __name__ == "__main__":
    main()
