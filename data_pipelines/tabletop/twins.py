"""Counterfactual twins of tabletop dialogues: the same scene and question, the other answer, another target.

  python -m data_pipelines.tabletop.twins --data data/tabletop            # train -> twins.arrayrecord

Every dialogue record of the world has one scene and one target, so nothing in it shows the Guesser
what a "no" changes: most yes / no questions name the object they ask about, and "the named object"
is the target after a "yes" (and of most open answers) but not after a "no". A twin keeps a record's
image, request, earlier turns and one question word for word (by default its last yes / no question;
`--turns`: TURNS), gives that question another answer (the other polarity, or another value), and
makes the target an object that answer fits (one of the objects the earlier turns left). Where the
new answer leaves several objects, the scripted annotator continues the dialogue for the new target
as it would have (new topics only). The pair then differs in the answer and what
follows, and the box that goes with it. A twin's earlier answers stay true for its target, since it
is one of the objects they left.

Records are read and written through `data_pipelines.records`, so any record with the tabletop meta
(the world's splits, self-play output that carries it) can be twinned. Deterministic per (seed,
record index); records without such a turn, or whose question no other candidate answers
otherwise, have no twin.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from collections.abc import Iterator

import numpy as np

from data_pipelines.records import Record, RecordReader, write_records
from data_pipelines.tabletop import annotator, language, vocab
from data_pipelines.tabletop.annotator import Turn
from data_pipelines.tabletop.config import TWIN_TURNS as TURNS
from data_pipelines.tabletop.config import TWINS_FILE
from data_pipelines.tabletop.scene import Scene
from data_pipelines.tabletop.semantics import Answer, Question, answer_kind, answer_question, update

_TWIN_STREAM = 7  # rng stream id, apart from the world's split ids


def _key(q: Question, a) -> tuple:
    """What an answer says, without its wording or a correction: the polarity, or the value named."""
    return (a.polarity,) if q.kind == "yn" else (a.attr, a.value)


def twin_turns(meta: dict, which: str = "last") -> list[int]:
    """The turns of a record's dialogue that get a twin under `which` (TURNS)."""
    if which not in TURNS:
        raise ValueError(f"twin turns {which!r}: expected one of {TURNS}")
    dialogue = meta.get("dialogue") or []
    yn = [k for k, t in enumerate(dialogue) if answer_kind(t) in ("yes", "no")]
    return {"last": yn[-1:], "yn": yn, "all": list(range(len(dialogue)))}[which]


def twin(record: Record, rng: np.random.Generator, *, turn: int | None = None, max_turns: int = 5) -> Record | None:
    """The record's twin at dialogue turn `turn` (default: its last yes / no turn; see the module
    docstring), or None when it has none there."""
    meta = record.meta
    if meta.get("world") != "tabletop":
        return None
    dialogue = meta.get("dialogue") or []
    if turn is None:
        last = twin_turns(meta, "last")
        if not last:
            return None
        turn = last[0]
    k = turn
    scene, style = Scene.from_meta(meta), meta["style"]
    q = Question.from_json(dialogue[k]["question"])
    before = [int(i) for i in (dialogue[k - 1]["after"] if k else meta["candidates0"])]
    said = _key(q, Answer(**dialogue[k]["answer"]))
    others = [i for i in before if i != record.target and _key(q, answer_question(scene, i, before, q)) != said]
    if not others:
        return None
    target = others[int(rng.integers(len(others)))]
    a = answer_question(scene, target, before, q, rng, language.P_CORRECT[style])
    after = update(scene, before, q, a)
    if target not in after or len(after) >= len(before):  # an open answer that does not narrow the set
        return None
    q_text = record.turns[k][0]
    turn_k = Turn(q, a, q_text, language.render_answer(scene, q, a, style, rng), before, after)
    used = {str(t["topic"]) for t in dialogue[: k + 1]}
    rest = annotator.script_dialogue(scene, target, after, style, rng, max_turns - k - 1, used=used)
    if rest is None:
        return None
    new_turns = [turn_k, *rest]
    o = scene.objects[target]
    new_meta = {**meta, "dialogue": [*dialogue[:k], *(t.to_json() for t in new_turns)],
                "heldout_combo": (o.colour, o.category) in vocab.HELDOUT_COMBOS,
                "twin_of": record.image_id, "twin_turn": k}
    return dataclasses.replace(record, image_id=f"{record.image_id}-twin{k}", target=target,
                               turns=[*record.turns[:k], *((t.q_text, t.a_text) for t in new_turns)],
                               meta=new_meta)


def twins(records: Iterator[Record], *, which: str = "last", seed: int = 0, max_turns: int = 5,
          counts: dict | None = None) -> Iterator[Record]:
    """The twins of a stream of records, in order (`which`: TURNS), counted by the kind of the answer
    they give in `counts`."""
    counts = counts if counts is not None else {}
    for n, r in enumerate(records):
        counts["records"] = counts.get("records", 0) + 1
        index = int(r.meta.get("index", n))
        made, rng = 0, np.random.default_rng([seed, _TWIN_STREAM, index])  # one stream per record
        for k in twin_turns(r.meta, which):
            t = twin(r, rng, turn=k, max_turns=max_turns)  # None for a record of another world
            if t is None:
                continue
            made += 1
            kind = answer_kind(t.meta["dialogue"][k])
            counts[f"twin_{kind}"] = counts.get(f"twin_{kind}", 0) + 1
            yield t
        if not made:
            counts["without_twin"] = counts.get("without_twin", 0) + 1


def write_twins(src: str, out: str, *, which: str = "last", seed: int = 0, max_turns: int = 5,
                progress: bool = False) -> dict:
    """Writes the twins of the records in `src` to `out` (atomically); returns {count, and the counts
    of `twins`}."""
    reader = RecordReader(src)
    try:
        it = (reader[i] for i in range(len(reader)))
        if progress:
            from tqdm import tqdm

            it = tqdm(it, total=len(reader), desc=f"twins of {os.path.basename(src)}", unit="rec")
        counts: dict = {}
        n = write_records(out, twins(it, which=which, seed=seed, max_turns=max_turns, counts=counts))
    finally:
        reader.close()
    return {"count": n, **counts}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="world directory (reads <data>/<split>.arrayrecord)")
    p.add_argument("--split", default="train", help="records to twin")
    p.add_argument("--out", default=None, help="output file (default <data>/twins.arrayrecord)")
    p.add_argument("--turns", default="last", choices=TURNS,
                   help="which turns get a twin: the last yes / no turn, every yes / no turn, or every turn")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max_turns", type=int, default=5, help="the world's WorldConfig.max_turns")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    src = os.path.join(a.data, f"{a.split}.arrayrecord")
    if not os.path.exists(src):
        raise SystemExit(f"{src}: no such file (generate the world first: "
                         f"python -m data_pipelines.tabletop --out {a.data})")
    out = a.out or os.path.join(a.data, TWINS_FILE)
    counts = write_twins(src, out, which=a.turns, seed=a.seed, max_turns=a.max_turns, progress=not a.no_progress)
    print(f"{out}: {counts['count']} twins of {counts.get('records', 0)} records ({counts})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
