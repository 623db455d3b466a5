"""Where the Guesser's boxes land, by the kind of the dialogue's last answer: yes, no, open or none.

  python -m analysis.answer_kinds workdirs/r0_a [workdirs/r0_b ...] [--splits val,test] [--data data/tabletop]

A yes / no question usually names the object it asks about ("is it the small one?"). After a "yes"
that object is the target; after a "no" it is the one object the answer rules out. A Guesser that
grounds the question's words but not the answer's polarity lands on it. Per checkpoint, over the
dialogues of --splits together (greedy boxes with every turn, as MT-VG), grouped by the last turn's
answer (`semantics.answer_kind`; "none" = no turns) and by style (the held-out formal style, whose
words train never has, against the four training styles):

(and "all, SPLIT": each split alone, whose `target` is its MT-VG success rate)

  n          dialogues
  target     share of boxes on the target (IoU > 0.5 with its box, as MT-VG counts)
  ruled_out  share on an object the last answer ruled out (a candidate before it, not after)
  other      share on any other object or on none

Prints a markdown table; --out writes the numbers as JSON.
"""

from __future__ import annotations

import collections
import sys

import numpy as np

from analysis.group_tables import arguments, report
from data_pipelines.tabletop.semantics import answer_kind
from sinvig_jax import metrics
from sinvig_jax.evaluators.common import EvalData, load_role
from sinvig_jax.evaluators.grounding import guesser_boxes, hit_objects

KINDS = ("yes", "no", "open", "none")


def landing(data: EvalData, boxes: np.ndarray) -> list[tuple[str, bool, str]]:
    """Per record: (last answer kind, held-out style?, 'target' | 'ruled_out' | 'other')."""
    hit = metrics.box_iou(boxes, data.target_boxes()) > 0.5
    objects = hit_objects(boxes, data)
    out = []
    for i, r in enumerate(data.records):
        m = r.meta
        dialogue = m.get("dialogue") or []
        kind = answer_kind(dialogue[-1]) if dialogue else "none"
        where = "target" if hit[i] else "other"
        if dialogue and not hit[i]:
            before = dialogue[-2]["after"] if len(dialogue) > 1 else m["candidates0"]
            if objects[i] in before and objects[i] not in dialogue[-1]["after"]:
                where = "ruled_out"
        out.append((kind, bool(m.get("heldout_style")), where))
    return out


def table(rows: list[tuple[str, bool, str, str]]) -> dict[str, dict[str, float]]:
    """rows: (kind, formal, where, split) -> {group: {n, target, ruled_out, other}}."""
    groups: dict[str, list[str]] = collections.defaultdict(list)
    for kind, formal, where, split in rows:
        for key in (kind, f"{kind}, {'formal' if formal else 'training styles'}", "all", f"all, {split}"):
            groups[key].append(where)
    out = {}
    for key, ws in groups.items():
        c = collections.Counter(ws)
        out[key] = {"n": len(ws), **{w: c[w] / len(ws) for w in ("target", "ruled_out", "other")}}
    return out


def main(argv=None) -> int:
    p = arguments(__doc__)
    a = p.parse_args(argv)
    res = {}
    for ckpt in a.checkpoints:
        role = load_role(ckpt)
        rows = []
        for split in a.splits.split(","):
            data = EvalData.load(a.data or role.config.data.dir, split, a.max_records)
            boxes = guesser_boxes(role, data, dialogue=True, beam_size=1, batch_size=a.batch_size)
            rows += [(*x, split) for x in landing(data, boxes)]
        res[ckpt] = {"step": role.step, "groups": table(rows)}
    keys = ["all", *(f"all, {s}" for s in a.splits.split(","))]
    keys += [k for kind in KINDS for k in (kind, f"{kind}, training styles", f"{kind}, formal")]
    report(res, keys, title=f"Guesser boxes on {a.splits} together, by the last answer: on the target / on an "
           "object it ruled out", first="last answer",
           cell=lambda g: f"{100 * g['target']:.1f} / {100 * g['ruled_out']:.1f} ({g['n']})", out=a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
