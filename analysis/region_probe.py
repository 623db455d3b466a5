"""How well the training-only region heads of a checkpoint do on held-out scenes, per task.

  python -m analysis.region_probe --checkpoint workdirs/tabletop_r0 [--data data/tabletop] [--split val]

The heads (model.region_heads, model.candidate_head) read the encoder's image tokens. What they get
right on records the model never trained on says how far the encoder has bound the prompt to the
image cells. That is the state the Guesser, the Questioner and the stop predictor decode from. Per
task, over --max_examples examples of --split (teacher-forced forward, no decoding):

  word_acc     cells with an object whose argmax word piece is one of its description's
  pointer_acc  examples with a target cell (guesser, oracle) whose pointer argmax is that cell
  pointer_box  of those, the box head's argmax box at the pointer's argmax cell with IoU > 0.5 to the
               target box: a Guesser that reads its box off the encoder, to set beside the decoded one
  cand_acc     labelled cells (cell has an object, the record carries candidate sets) whose
               candidate logit has the right sign
  cand_exact   examples whose every labelled cell is right
  one_left     examples whose true set is a single object, and whose predicted set has exactly one
               member (so it could tell the stop predictor "clear"): rate among those, and the rate
               of a predicted single member among examples with several true candidates
  rank_acc     (model.relation_head) ranks from the left and from the right, of cells with an
               object, that the rank head's argmax gets right
  near_acc     cells nearest to something whose near head's argmax is one of those labels' pieces

Prints a markdown table; --out writes the numbers as JSON.
"""

from __future__ import annotations

import json

import jax
import numpy as np

from analysis.image_use import eval_arguments, load_probe
from sinvig_jax import metrics
from sinvig_jax.input_pipeline import TASKS
from sinvig_jax.tokenizer import bins_to_box


def bag_hits(logits: np.ndarray, words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per example: the cells with words whose argmax piece is one of them, and the cells with words."""
    mask = words > 0
    return (((logits.argmax(-1)[..., None] == words) & mask).any(-1).sum(-1).astype(float),
            mask.any(-1).sum(-1).astype(float))


def region_scores(words: np.ndarray, targets: np.ndarray, cands: np.ndarray | None, batch: dict,
                  relations: tuple[np.ndarray, np.ndarray] | None = None, bins: np.ndarray | None = None) -> dict:
    """Per-example sums for one batch (numpy): {name: float [B]} of hits and counts. `relations`: the
    relation head's (rank, near) logits over the grid, or None; `bins`: the box head's logits over the
    grid [B, N, 4, NUM_BINS], or None."""
    out = dict(zip(("word_hit", "word_n"), bag_hits(words, batch["region_words"]), strict=True))
    tc = batch["target_cell"]
    out["ptr_n"] = (tc >= 0).astype(float)
    out["ptr_hit"] = ((targets.argmax(-1) == tc) & (tc >= 0)).astype(float)
    if bins is not None:
        cell = targets.argmax(-1)
        picked = bins[np.arange(len(cell)), cell].argmax(-1)  # [B, 4] location bins
        boxes = np.stack([bins_to_box(picked[i], *batch["image_size"][i]) for i in range(len(cell))])
        iou = metrics.box_iou(boxes, np.asarray(batch["target_box"]))
        out["ptr_box_hit"] = ((iou > 0.5) & (tc >= 0)).astype(float)
    if cands is not None:
        lab = batch["region_cands"]
        m = lab >= 0
        pred = cands > 0
        right = (pred == (lab > 0)) & m
        out["cand_n"], out["cand_hit"] = m.sum(-1).astype(float), right.sum(-1).astype(float)
        rows = m.any(-1)
        out["rows"] = rows.astype(float)
        out["exact"] = (rows & (right.sum(-1) == m.sum(-1))).astype(float)
        true_one = rows & ((lab > 0).sum(-1) == 1)
        pred_one = (pred & m).sum(-1) == 1
        out["one_true"], out["one_true_pred_one"] = true_one.astype(float), (true_one & pred_one).astype(float)
        many = rows & ((lab > 0).sum(-1) > 1)
        out["many_true"], out["many_true_pred_one"] = many.astype(float), (many & pred_one).astype(float)
    if relations is not None:
        rank, near = relations
        lab = batch["region_rank"]
        m = lab >= 0
        out["rank_n"], out["rank_hit"] = m.sum((1, 2)).astype(float), ((rank.argmax(-1) == lab) & m).sum((1, 2))
        out["near_hit"], out["near_n"] = bag_hits(near, batch["region_near"])
    return out


def main(argv=None) -> dict[str, dict[str, float]]:
    p = eval_arguments(__doc__, 1024)
    p.add_argument("--out", help="write the table's numbers as JSON here")
    a = p.parse_args(argv)

    def check(config):
        if not config.model.get("region_heads", False):
            raise SystemExit(f"{a.checkpoint}: the model has no region heads (model.region_heads is False)")

    config, variables, step, model, batches = load_probe(a, check)
    with_cands = bool(config.model.get("candidate_head", False))
    with_rels = bool(config.model.get("relation_head", False))

    @jax.jit
    def heads(variables, image, enc_tokens, dec_inputs):
        out = model.apply(variables, image, enc_tokens, dec_inputs, method=model.forward_with_regions)
        return out[1], out[2], out[3], (out[4] if with_cands else None), (out[-2:] if with_rels else None)

    sums: dict[str, dict[str, float]] = {}
    for batch in batches:
        words, bins, targets, cands, rels = jax.device_get(heads(variables, batch["image"], batch["enc_tokens"],
                                                                 batch["dec_inputs"]))
        scores = region_scores(words, targets, cands, batch, rels, bins)
        for t in np.unique(batch["task_id"][batch["valid"]]):
            rows = batch["valid"] & (batch["task_id"] == t)
            acc = sums.setdefault(TASKS[int(t)].value, {"examples": 0.0})
            acc["examples"] += float(rows.sum())
            for k, v in scores.items():
                acc[k] = acc.get(k, 0.0) + float(v[rows].sum())

    ratio = lambda s, num, den: round(s[num] / s[den], 3) if s.get(den) else None  # noqa: E731
    table = {task: {"examples": int(s["examples"]), "word_acc": ratio(s, "word_hit", "word_n"),
                    "pointer_acc": ratio(s, "ptr_hit", "ptr_n"), "pointer_box": ratio(s, "ptr_box_hit", "ptr_n"),
                    "cand_acc": ratio(s, "cand_hit", "cand_n"),
                    "cand_exact": ratio(s, "exact", "rows"),
                    "one_left_pred_one": ratio(s, "one_true_pred_one", "one_true"),
                    "several_left_pred_one": ratio(s, "many_true_pred_one", "many_true"),
                    "rank_acc": ratio(s, "rank_hit", "rank_n"), "near_acc": ratio(s, "near_hit", "near_n")}
             for task, s in sorted(sums.items())}
    cols = ["examples", "word_acc", "pointer_acc", "pointer_box", "cand_acc", "cand_exact", "one_left_pred_one",
            "several_left_pred_one"] + (["rank_acc", "near_acc"] if with_rels else [])
    print(f"region heads of {a.checkpoint} (step {step}) on {a.split}:\n")
    print("| task | " + " | ".join(cols) + " |")
    print("|---" * (len(cols) + 1) + "|")
    for task, row in table.items():
        print(f"| {task} | " + " | ".join("-" if row[c] is None else str(row[c]) for c in cols) + " |")
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"checkpoint": a.checkpoint, "step": step, "split": a.split, "tasks": table}, f, indent=1)
    return table


if __name__ == "__main__":
    main()
