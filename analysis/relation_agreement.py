"""How often the relation head's targets answer the tabletop dialogues' relational questions.

  python -m analysis.relation_agreement --data data/tabletop --split train [--config configs/X.py] [--tokenizer PATH]

The head's targets (`input_pipeline.relation_targets`) come from boxes and labels alone: a cell's rank
among its label's objects from the left / right, and the labels it is the nearest object of its label
to. The world's yes/no questions mean something relative to the dialogue's candidates instead: "is
it the second one from the left?" ranks the candidates the question's words fit, "is it the one near
the bowl?" picks the candidate closest to the bowl (`data_pipelines/tabletop/semantics.py`). For each
such question this counts whether the targets of the object the question names say the same thing:

  order: the named object's rank from that side is k - 1 (ranks capped as the head caps them);
  near:  the named object's near bag holds the landmark's label pieces.

A question whose words fit no candidate (a 'no' question naming none) is counted apart.
"""

from __future__ import annotations

import argparse
import collections
import json
import os

from data_pipelines.records import read_records
from data_pipelines.tabletop import scene_from_meta
from data_pipelines.tabletop.semantics import Description, match
from sinvig_jax import config_lib
from sinvig_jax import input_pipeline as ip
from sinvig_jax import tokenizer as tk


def agreement(records, tok: tk.Tokenizer, grid: int) -> dict:
    counts: dict[str, collections.Counter] = {k: collections.Counter() for k in ("order", "near")}
    for r in records:
        dialogue = r.meta.get("dialogue") or []
        if not dialogue:
            continue
        scene = scene_from_meta(r.meta)
        owner = ip.cell_objects(r, grid)
        rel = ip.relation_targets(r, tok, owner)
        cell_of = {int(o): c for c, o in enumerate(owner) if o >= 0}
        labels = [str(x).strip() for x in r.labels]
        cands = list(r.meta["candidates0"])
        for turn in dialogue:
            q = turn["question"]
            desc = Description.from_json(q["desc"])
            kind = "order" if desc.order is not None else "near" if desc.near is not None else None
            if q["kind"] == "yn" and kind is not None:
                c = counts[kind]
                c["questions"] += 1
                named = match(scene, desc, cands)
                if not named:
                    c["names_no_candidate"] += 1
                elif named[0] not in cell_of:
                    c["named_object_without_a_cell"] += 1
                else:
                    cell = cell_of[named[0]]
                    if kind == "order":
                        k, direction = desc.order
                        side = 0 if direction == "left" else 1
                        c["agrees"] += int(rel["region_rank"][cell, side]) == min(k - 1, ip.RELATION_RANKS - 1)
                    else:
                        pieces = tok.encode(labels[desc.near])
                        bag = set(rel["region_near"][cell].tolist())
                        c["agrees"] += all(p in bag for p in pieces)
                        c["landmark_shares_the_label"] += labels[desc.near] == labels[named[0]]
            cands = list(turn["after"])
    out = {}
    for kind, c in counts.items():
        scored = c["questions"] - c["names_no_candidate"] - c["named_object_without_a_cell"]
        out[kind] = {**dict(c), "agreement": round(c["agrees"] / scored, 4) if scored else None}
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="train")
    p.add_argument("--tokenizer", default=None, help="default: DATA/tokenizer.model")
    p.add_argument("--config", default="configs/tabletop_tiny.py", help="the model whose image grid the targets use")
    a = p.parse_args(argv)
    tok = tk.Tokenizer.load(a.tokenizer or os.path.join(a.data, "tokenizer.model"))
    grid = ip.image_grid(config_lib.load_config(a.config).model)
    out = agreement(read_records(os.path.join(a.data, f"{a.split}.arrayrecord")), tok, grid)
    print(json.dumps({"data": a.data, "split": a.split, **out}, indent=1))
    return out


if __name__ == "__main__":
    main()
