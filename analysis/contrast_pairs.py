"""Does the Guesser read a yes / no answer? Contrast pairs: each dialogue beside its twin with that answer flipped.

  python -m analysis.contrast_pairs workdirs/r0_a [workdirs/r0_b ...] [--splits val,test] [--data data/tabletop]

The twin of a dialogue (`data_pipelines.tabletop.twins`, its last yes / no turn) keeps the image, the
request, the earlier turns and that question word for word, gives the question the other answer and
takes as target an object that answer fits. Where the flipped turn is the dialogue's last and the
twin ends there too, the two prompts differ in the answer's words alone and their targets differ:
a minimal pair (as the contrast sets of Gardner et al., 2020). A Guesser that ignores the answer
gets at most one of a minimal pair right; one that reads it gets both. Per checkpoint, over the
dialogues of --splits that have such a twin (greedy boxes with every turn, as MT-VG), by the
original's last answer:

  n            pairs
  original     share of the original dialogues' boxes on their target (IoU > 0.5, as MT-VG counts)
  twin         the same for the twins
  both         pairs with both boxes on their targets
  twin_on_orig twins whose box is on the original's target: the answer's flip changed nothing
  same_box     pairs whose two boxes overlap with IoU > 0.5

"continued" pairs are those whose twin goes on after the flipped answer (the annotator asks more for
the new target), so the prompts differ by more than the answer. Prints a markdown table; --out
writes the numbers as JSON.
"""

from __future__ import annotations

import collections
import sys

import numpy as np

from analysis.group_tables import arguments, report
from data_pipelines.tabletop import twins as twins_lib
from data_pipelines.tabletop.semantics import answer_kind
from sinvig_jax import metrics
from sinvig_jax.evaluators.common import EvalData, load_role
from sinvig_jax.evaluators.grounding import guesser_boxes, hit_objects

COLUMNS = ("original", "twin", "both", "twin_on_orig", "same_box")


def contrast_pairs(data: EvalData, seed: int = 0) -> tuple[EvalData, EvalData, list[str]]:
    """(originals, twins, group per pair): the records of `data` that have a last-yes / no-turn twin,
    their twins in the same order, and per pair "minimal: yes" / "minimal: no" (the flipped turn is
    the last of both dialogues) or "continued: yes" / "continued: no" (by the original's answer)."""
    by_id = {r.image_id: r for r in data.records}
    originals, twins, groups = [], [], []
    for t in twins_lib.twins(iter(data.records), which="last", seed=seed):
        r = by_id[t.meta["twin_of"]]
        k = int(t.meta["twin_turn"])
        kind = answer_kind(r.meta["dialogue"][k])
        minimal = len(r.turns) == k + 1 and len(t.turns) == k + 1
        originals.append(r)
        twins.append(t)
        groups.append(f"{'minimal' if minimal else 'continued'}: {kind}")
    return (EvalData(originals, split=data.split, path=data.path), EvalData(twins, split=f"{data.split} twins"),
            groups)


def pair_scores(orig: EvalData, twin: EvalData, orig_boxes: np.ndarray, twin_boxes: np.ndarray
                ) -> dict[str, np.ndarray]:
    """Per pair, bool [N] for each of COLUMNS."""
    hit_o = metrics.box_iou(orig_boxes, orig.target_boxes()) > 0.5
    hit_t = metrics.box_iou(twin_boxes, twin.target_boxes()) > 0.5
    on_orig = hit_objects(twin_boxes, twin) == np.asarray([r.target for r in orig.records])
    same = metrics.box_iou(orig_boxes, twin_boxes) > 0.5
    return {"original": hit_o, "twin": hit_t, "both": hit_o & hit_t, "twin_on_orig": on_orig, "same_box": same}


def table(groups: list[str], scores: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """{group: {n, each of COLUMNS as a share}} for each group, "minimal" and "all"."""
    members: dict[str, list[int]] = collections.defaultdict(list)
    for i, g in enumerate(groups):
        for key in (g, g.split(":")[0], "all"):
            members[key].append(i)
    return {key: {"n": len(ix), **{c: float(scores[c][ix].mean()) for c in COLUMNS}} for key, ix in members.items()}


def main(argv=None) -> int:
    p = arguments(__doc__)
    p.add_argument("--seed", type=int, default=0, help="the twins' seed")
    a = p.parse_args(argv)
    res = {}
    for ckpt in a.checkpoints:
        role = load_role(ckpt)
        groups, scores = [], collections.defaultdict(list)
        for split in a.splits.split(","):
            orig, twin, g = contrast_pairs(EvalData.load(a.data or role.config.data.dir, split, a.max_records), a.seed)
            boxes = [guesser_boxes(role, d, dialogue=True, beam_size=1, batch_size=a.batch_size) for d in (orig, twin)]
            groups += g
            for c, v in pair_scores(orig, twin, *boxes).items():
                scores[c].append(v)
        res[ckpt] = {"step": role.step, "groups": table(groups, {c: np.concatenate(v) for c, v in scores.items()})}
    keys = ["all", "minimal", "minimal: yes", "minimal: no", "continued", "continued: yes", "continued: no"]
    report(res, keys, title=f"Contrast pairs on {a.splits}: " + " / ".join(COLUMNS) + " (% of pairs)",
           first="pairs (original's answer)",
           cell=lambda g: " / ".join(f"{100 * g[c]:.1f}" for c in COLUMNS) + f" ({g['n']})", out=a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
