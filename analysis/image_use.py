"""Does a checkpoint look at the image, and at the words? Per-task val loss with the true inputs vs the
images shifted by one row among the batch's examples of the same task (every example gets another
record's picture), and vs the encoder text shifted likewise (another record's prompt of the same task:
request, dialogue, question; the fixed caption and detection prompts cannot change).

  python -m analysis.image_use --checkpoint workdirs/tabletop_r0 [--data data/tabletop] [--split val]

A model that ignores the image scores the same with both images; the gap (shuffled - true, nats per
target token) is what the picture is worth to each role, and the text gap what the prompt is worth
(a Guesser that finds objects but does not read the request has an image gap and no text gap).
Teacher-forced, plain cross-entropy (no label smoothing or soft bins) on the tasks the checkpoint
was trained on, --max_examples examples in all. Prints a markdown table.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from sinvig_jax import checkpoint as ckpt_lib
from sinvig_jax.input_pipeline import TASKS, make_eval_batches, trained_tasks
from sinvig_jax.losses import cross_entropy, task_sums
from sinvig_jax.models import build_model
from sinvig_jax.tokenizer import Tokenizer


def shift_within_task(x: np.ndarray, task_id: np.ndarray) -> np.ndarray:
    """Rows of x moved by one place among the rows of the same task (eval batches hold all tasks of one
    record next to each other, so a plain shift would mostly pair a row with its own record)."""
    out = x.copy()
    for t in np.unique(task_id):
        rows = np.flatnonzero(task_id == t)
        out[rows] = x[np.roll(rows, 1)]
    return out


def eval_arguments(doc: str, max_examples: int) -> argparse.ArgumentParser:
    """The command line of the checkpoint probes: --checkpoint, --data, --split, --max_examples, --batch_size."""
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", help="dataset dir (default: the checkpoint config's data.dir)")
    p.add_argument("--split", default="val")
    p.add_argument("--max_examples", type=int, default=max_examples, help="examples over all tasks")
    p.add_argument("--batch_size", type=int, default=64)
    return p


def load_probe(a: argparse.Namespace, check=None):
    """(config, variables, step, model, batches): the checkpoint of `a.checkpoint` and eval batches of
    `a.split` for every task it was trained on. `check(config)` runs before the batches are made."""
    config, variables, step = ckpt_lib.load_for_inference(a.checkpoint)
    if check is not None:
        check(config)
    if a.data:
        config.data.dir = a.data
    tok = Tokenizer.load(config.tokenizer.path)
    batches = make_eval_batches(config, tok, a.split, tasks=[t.value for t in trained_tasks(config)],
                                max_examples=a.max_examples, batch_size=a.batch_size)
    return config, variables, step, build_model(config.model), batches


def main(argv=None) -> dict[str, dict[str, float]]:
    a = eval_arguments(__doc__, 768).parse_args(argv)
    config, variables, step, model, batches = load_probe(a)

    @jax.jit
    def losses(v, b):
        logits = model.apply(v, b["image"], b["enc_tokens"], b["dec_inputs"])
        w = (b["dec_targets"] > 0).astype(jnp.float32) * b["valid"][:, None]
        loss, _ = cross_entropy(logits, b["dec_targets"], w, 0.0)
        return task_sums(loss, w, b["task_id"])

    out: dict[str, dict[str, float]] = {}
    for name, key, shift in (("true", "image", 0), ("shuffled", "image", 1), ("shuffled_text", "enc_tokens", 1)):
        tot, n = np.zeros(len(TASKS)), np.zeros(len(TASKS))
        for b in batches:
            if shift:
                b = dict(b, **{key: shift_within_task(b[key], b["task_id"])})
            s, w = jax.device_get(losses(variables, b))
            tot, n = tot + s, n + w
        out[name] = {t.value: float(tot[i] / n[i]) for i, t in enumerate(TASKS) if n[i] > 0}
    print(f"checkpoint {a.checkpoint} step {step}, split {a.split}: val loss per target token (nats)\n")
    print("| task | true inputs | shuffled images | image gap | shuffled text | text gap |\n|---|---|---|---|---|---|")
    for t in out["true"]:
        tr, im, tx = out["true"][t], out["shuffled"][t], out["shuffled_text"][t]
        print(f"| {t} | {tr:.3f} | {im:.3f} | {im - tr:+.3f} | {tx:.3f} | {tx - tr:+.3f} |")
    return out


if __name__ == "__main__":
    main()
