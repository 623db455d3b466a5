"""Do the model Oracle's answers in kept self-play games say what the world's truthful user says?

  python -m analysis.oracle_answers workdirs/evolve_main_s0/r1/selfplay/selfplay_r1.arrayrecord [...] \\
      [--data data/tabletop] [--examples 8]

Self-play keeps a game when its final box hits the target, whatever its answers said, and the next
round trains every role on the kept games: the Questioner on the questions, the Guesser on the
dialogue and the box, the Oracle on its own answers. This counts how much of that data is wrong.
Each kept game's image is a pool record of the tabletop world (its `image_id` names it, and its
`meta` holds the scene graph), so every question can be put to the world's truthful user
(`semantics.answer_question`, the target the game's) and its answer compared with the model Oracle's:

  yes / no question   the same polarity ("yes, that's it." and "yes." agree; "the one on the right." does not)
  open question       the same colour, side and ordinal words as the truthful answer (an order question:
                      the ordinal; one about size or category is not checked)
  not understood      the world's parser reads no question in it (counted apart)

On the world's own val dialogues (truthful answers in five styles; `--split val` on val.arrayrecord)
every checked answer agrees: the check itself reads the world's answers right.

Per file: turns by question kind and their agreement, games whose every answer agrees, games whose
request alone singles out the target (the objects its words fit, by the scene graph: nothing left for
the dialogue to do), and a few disagreeing turns (question, model answer, truthful answer).
"""

from __future__ import annotations

import argparse
import collections
import os
import sys

import numpy as np

from data_pipelines.records import read_records
from data_pipelines.tabletop import language, semantics
from data_pipelines.tabletop.scene import scene_from_meta
from sinvig_jax import answer_words as dl


def pool_scenes(data: str, split: str) -> dict[str, object]:
    return {r.image_id: r.meta["scene"] for r in read_records(os.path.join(data, f"{split}.arrayrecord"))}


def pool_id(image_id: str) -> str:
    """'unlabeled-000001-t4' (a game on a pool image) -> 'unlabeled-000001'."""
    head, _, tail = image_id.rpartition("-")
    return head if tail.startswith("t") and tail[1:].isdigit() else image_id


def agrees(q: semantics.Question, model: str, truthful: str) -> bool | None:
    """None: an open question whose truthful answer has no colour, side or ordinal word (size, category)."""
    if q.kind == "yn":
        return dl.polarity(model) == dl.polarity(truthful)
    want, got = dl.attributes(truthful), dl.attributes(model)
    if not any(want.values()):
        return None
    # an order answer ("the first one") leaves its side to the question
    kinds = ("ordinal",) if q.topic == "order" else ("colour", "side", "ordinal")
    return all(got[k] == want[k] for k in kinds if want[k])


def request_candidates(scene, target: int, request: str, request_desc: dict | None) -> list[int]:
    """The objects the request fits, as the world's user counts them (all, when the target is not one):
    a world record's own description, else the words of a generated request read as a description."""
    if request_desc is not None:
        desc = semantics.Description.from_json(request_desc)
    else:
        q = language.parse_question(request or "", scene)
        desc = q.desc if q is not None else semantics.Description(category=scene.objects[target].category)
    cands = semantics.match(scene, desc)
    return cands if target in cands else list(range(len(scene.objects)))


def judge(scene, target: int, turns, request: str = "", request_desc: dict | None = None) -> list[dict]:
    """One row per turn: kind ('yn' | 'open' | 'unparsed'), agreement, the truthful answer."""
    rng = np.random.default_rng(0)
    cands, rows = request_candidates(scene, target, request, request_desc), []
    for question, answer in turns:
        q = language.parse_question(question, scene)
        if q is None:
            rows.append({"kind": "unparsed", "agree": None, "question": question, "model": answer, "truthful": ""})
            continue
        a = semantics.answer_question(scene, target, cands, q)
        truthful = language.render_answer(scene, q, a, "terse", rng)
        rows.append({"kind": q.kind, "topic": q.topic, "agree": agrees(q, answer, truthful), "question": question,
                     "model": answer, "truthful": truthful})
        after = semantics.update(scene, cands, q, a)
        cands = after if target in after else cands
    return rows


def report(path: str, scenes: dict, examples: int) -> list[str]:
    turns = collections.Counter()
    agree = collections.Counter()
    games = all_agree = no_turns = unique = 0
    bad: list[dict] = []
    for r in read_records(path):
        meta = scenes.get(pool_id(r.image_id))
        if meta is None:
            raise SystemExit(f"error: {r.image_id} of {path} is not in the pool split (--data, --split)")
        scene, desc = scene_from_meta({"scene": meta}), (r.meta or {}).get("request_desc")
        rows = judge(scene, int(r.target), r.turns, r.request, desc)
        unique += request_candidates(scene, int(r.target), r.request, desc) == [int(r.target)]
        games += 1
        no_turns += not rows
        all_agree += bool(rows) and all(x["agree"] is not False and x["kind"] != "unparsed" for x in rows)
        for x in rows:
            key = {"yn": "yes / no", "unparsed": "unparsed"}.get(x["kind"]) or (
                f"open ({x['topic']})" if x["agree"] is not None else "open, unchecked")
            turns[key] += 1
            agree[key] += bool(x["agree"])
            if x["agree"] is False and len(bad) < examples:
                bad.append(x)
    n = sum(turns.values())
    out = [f"## {path}", "", f"{games} kept games, {n} turns ({n / max(games, 1):.2f} a game); {no_turns} games "
           f"without a question; of the games with questions, every answer understood and none disagreeing in "
           f"{all_agree} ({100 * all_agree / max(games - no_turns, 1):.1f}%); the request alone singles out the "
           f"target (by the scene graph) in {unique} ({100 * unique / max(games, 1):.1f}%)", "",
           "| question | turns | answers that agree |", "|---|---:|---:|"]
    for key, k in turns.most_common():
        cell = "-" if key in ("unparsed", "open, unchecked") else f"{agree[key]} ({100 * agree[key] / k:.1f}%)"
        out.append(f"| {key} | {k} | {cell} |")
    parsed = n - turns["unparsed"] - turns["open, unchecked"]
    out += [f"| all checked | {parsed} | {sum(agree.values())} ({100 * sum(agree.values()) / max(parsed, 1):.1f}%) |",
            "", "| question | model Oracle | truthful |", "|---|---|---|"]
    out += [f"| {x['question']} | {x['model']} | {x['truthful']} |" for x in bad]
    return out + [""]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("files", nargs="+", help="self-play arrayrecord files (kept games)")
    p.add_argument("--data", default="data/tabletop", help="the tabletop world whose pool the games were played on")
    p.add_argument("--split", default="unlabeled", help="the pool split")
    p.add_argument("--examples", type=int, default=8, help="disagreeing turns shown per file")
    a = p.parse_args(argv)
    scenes = pool_scenes(a.data, a.split)
    for path in a.files:
        print("\n".join(report(path, scenes, a.examples)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
