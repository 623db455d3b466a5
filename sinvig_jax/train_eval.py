"""Evaluation during training on val: teacher-forced token accuracy per task, and Guesser success
(IoU > 0.5 with greedy decoding), as `val/*` metrics. The trainer jits `make_eval_step` and calls
`evaluate_val` every `train.eval_every` steps; the full evaluators are sinvig_jax/evaluate.py."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from sinvig_jax.input_pipeline import TASKS  # task_id in batches indexes TASKS
from sinvig_jax.losses import cross_entropy, task_sums


def make_eval_step(model):
    """A jittable (variables, batch) -> per-task (correct, tokens) sums of teacher-forced token accuracy
    (float32 [len(TASKS)] each; padding rows, `valid` 0, count nothing)."""

    def eval_step(variables, batch):
        logits = model.apply(variables, batch["image"], batch["enc_tokens"], batch["dec_inputs"], train=False)
        targets = batch["dec_targets"]
        weights = (targets > 0).astype(jnp.float32) * batch["valid"][:, None]
        _, correct = cross_entropy(logits, targets, weights, 0.0)
        corr_k, w_k = task_sums(correct, weights, batch["task_id"])
        return corr_k, w_k

    return eval_step


def evaluate_val(variables, eval_step, grounder, val_batches, tok_batches) -> dict[str, float]:
    """Val metrics: token accuracy per task (teacher forcing) and Guesser success rate (IoU > 0.5)."""
    from sinvig_jax.boxes import box_iou

    out: dict[str, float] = {}
    corr = np.zeros(len(TASKS))
    tot = np.zeros(len(TASKS))
    for batch in tok_batches:
        c, w = jax.device_get(eval_step(variables, batch))
        corr += c
        tot += w
    for k, task in enumerate(TASKS):
        if tot[k] > 0:
            out[f"val/{task.value}_token_acc"] = float(corr[k] / tot[k])
    hits, ious = [], []
    for batch in val_batches:
        boxes = np.asarray(grounder(variables, batch))  # [B, 4] pixel xyxy
        valid = np.asarray(batch["valid"]) > 0
        iou = box_iou(boxes, np.asarray(batch["target_box"]))
        hits.extend((iou > 0.5)[valid].tolist())
        ious.extend(iou[valid].tolist())
    if hits:
        out["val/guesser_success"] = float(np.mean(hits))
        out["val/guesser_mean_iou"] = float(np.mean(ious))
    return out
