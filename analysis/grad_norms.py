"""Gradient norm of each loss term of the train step, per training batch, at a checkpoint.

  python -m analysis.grad_norms --checkpoint workdirs/r0_cand --batches 24

The trainer clips the summed gradient to optim.clip_norm before AdamW, so each term's share of an update
is set by its gradient's norm, not by its loss value. For each of --batches batches of the checkpoint's own
training mixture (its config's input pipeline, in-process), prints the batch's task and text width and,
per term, the loss, the norm of its gradient over all parameters and over the encoder only:

  token   the decoder's target-token cross-entropy (the config's label smoothing and soft bins)
  word    region word head      box     region box head (train.region_cells cells)
  target  the pointer           cand    the candidate head (with model.candidate_head)

Unweighted: multiply by train.region_loss_weight / candidate_loss_weight for the trainer's mix. Terms
with no labels in a batch (the pointer in a detection batch) show 0. The terms are the trainer's
(`losses.loss_terms`) on a deterministic forward (no dropout). One compile per batch shape, so the
first batch of each width is slow.
"""

from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax

from sinvig_jax import checkpoint as ckpt_lib
from sinvig_jax import input_pipeline as ip
from sinvig_jax import losses
from sinvig_jax.models import build_model
from sinvig_jax.tokenizer import Tokenizer


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="a workdir or step directory")
    p.add_argument("--batches", type=int, default=24)
    a = p.parse_args(argv)
    config, variables, step = ckpt_lib.load_for_inference(a.checkpoint)
    if not config.model.get("region_heads", False):
        raise SystemExit("grad_norms.py needs a checkpoint trained with model.region_heads")
    cand = bool(config.model.get("candidate_head", False))
    model = build_model(config.model)
    config.data.num_workers = 0
    it = ip.make_train_iterator(config, Tokenizer.load(config.tokenizer.path))
    region_cells = int(config.train.get("region_cells", 0))
    names = ["token", "word", "box", "target"] + (["cand"] if cand else [])
    keys = ("image", "enc_tokens", "dec_inputs", "dec_targets") + ip.REGION_KEYS

    def term_vector(params, b):  # the trainer's loss terms (losses.loss_terms), unweighted, as one vector
        cells, words, bins, _ = losses.region_cell_targets(b, region_cells)
        out = model.apply({"params": params}, b["image"], b["enc_tokens"], b["dec_inputs"], train=False,
                          method=model.forward_with_regions, region_cells=cells)
        terms, *_ = losses.loss_terms(out, b, words, bins, label_smoothing=float(config.train.label_smoothing),
                                  bin_sigma=float(config.train.get("bin_label_sigma", 0.0)), regions=True,
                                  cand_head=cand)
        v = jnp.stack([terms[n] for n in names])
        return v, v

    @jax.jit
    def norms(params, b):  # one forward pass, one backward per term
        jac, loss = jax.jacrev(term_vector, has_aux=True)(params, b)  # leaves [len(names), ...]
        per_term = [jax.tree.map(lambda x, i=i: x[i], jac) for i in range(len(names))]
        return (jnp.stack([optax.tree.norm(g) for g in per_term]),
                jnp.stack([optax.tree.norm(g["encoder"]) for g in per_term]), loss)

    print(f"{a.checkpoint} (step {step}): per term, loss / grad norm (all params) / grad norm (encoder)")
    print("| batch task | encoder width | " + " | ".join(names) + " |")
    print("|---|---|" + "---|" * len(names))
    for _ in range(a.batches):
        local = next(it)
        b = {key: jnp.asarray(local[key]) for key in keys}
        g_all, g_enc, loss = jax.device_get(norms(variables["params"], b))
        task = ip.TASKS[int(np.bincount(np.asarray(local["task_id"])).argmax())].value
        cells = " | ".join(f"{loss[i]:.2f} / {g_all[i]:.2f} / {g_enc[i]:.2f}" for i in range(len(names)))
        print(f"| {task} | {b['enc_tokens'].shape[1]} | {cells} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
