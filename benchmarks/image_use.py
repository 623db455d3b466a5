"""Does a checkpoint look at the image? Per-task val loss with the true images vs images shifted by one
row of the batch (every example gets another scene's picture).

  python benchmarks/image_use.py --checkpoint workdirs/tabletop_r0 [--data data/tabletop] [--split val]

A model that ignores the image scores the same on both; the gap (shuffled - true, nats per target
token) is what the picture is worth to each role. Teacher-forced, plain cross-entropy (no label
smoothing or soft bins) on the tasks the checkpoint was trained on, --max_examples examples in all.
Prints a markdown table.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from sinvig_jax import checkpoint as ckpt_lib  # noqa: E402
from sinvig_jax.input_pipeline import TASKS, make_eval_batches, task_weights  # noqa: E402
from sinvig_jax.models import build_model  # noqa: E402
from sinvig_jax.tokenizer import Tokenizer  # noqa: E402
from sinvig_jax.train import cross_entropy, task_sums  # noqa: E402


def main(argv=None) -> dict[str, dict[str, float]]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", help="dataset dir (default: the checkpoint config's data.dir)")
    p.add_argument("--split", default="val")
    p.add_argument("--max_examples", type=int, default=768, help="examples over all tasks")
    p.add_argument("--batch_size", type=int, default=64)
    a = p.parse_args(argv)

    config, variables, step = ckpt_lib.load_for_inference(a.checkpoint)
    if a.data:
        config.data.dir = a.data
    tok = Tokenizer.load(config.tokenizer.path)
    model = build_model(config.model)
    trained = set(task_weights(config)).union(*(task_weights(config, s) for s in config.data.get("source_tasks", {})))
    batches = make_eval_batches(config, tok, a.split, tasks=[t.value for t in TASKS if t in trained],
                                max_examples=a.max_examples, batch_size=a.batch_size)

    @jax.jit
    def losses(v, b):
        logits = model.apply(v, b["image"], b["enc_tokens"], b["dec_inputs"])
        w = (b["dec_targets"] > 0).astype(jnp.float32) * b["valid"][:, None]
        loss, _ = cross_entropy(logits, b["dec_targets"], w, 0.0)
        return task_sums(loss, w, b["task_id"])

    out: dict[str, dict[str, float]] = {}
    for name, shift in (("true", 0), ("shuffled", 1)):
        tot, n = np.zeros(len(TASKS)), np.zeros(len(TASKS))
        for b in batches:
            b = dict(b, image=np.roll(b["image"], shift, axis=0))
            s, w = jax.device_get(losses(variables, b))
            tot, n = tot + s, n + w
        out[name] = {t.value: float(tot[i] / n[i]) for i, t in enumerate(TASKS) if n[i] > 0}
    print(f"checkpoint {a.checkpoint} step {step}, split {a.split}: val loss per target token (nats)\n")
    print("| task | true images | shuffled images | gap |\n|---|---|---|---|")
    for t in out["true"]:
        print(f"| {t} | {out['true'][t]:.3f} | {out['shuffled'][t]:.3f} | {out['shuffled'][t] - out['true'][t]:+.3f} |")
    return out


if __name__ == "__main__":
    main()
