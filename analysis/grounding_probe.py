"""Grounding probe: a short in-memory training run on the Guesser and detection tasks, to compare model
variants by how soon the Guesser finds objects and reads the request.

  python -m analysis.grounding_probe --steps 1200 [--config configs/tabletop_tiny.py] [--config.k=v ...]
  python -m analysis.grounding_probe --steps 1000 --config.model.resnet_stages=2     # 8x8 image grid
  python -m analysis.grounding_probe --steps 1200 --detection_attributes             # "red star" labels
  python -m analysis.grounding_probe --steps 800 --config.model.region_heads=True    # dense grounding heads

Trains from scratch on the first --train records of the tabletop `refer` split (requests that alone
pick the target; tasks guesser + detection, every example of each record kept in memory, batches drawn
uniformly with replacement, encoder text cut to the longest training prompt) with the config's model,
optimiser and loss, and every --eval_every steps reports on --eval records of `refer` held out after
the training ones and on the first --eval `val` dialogues:

  success      greedy Guesser box IoU > 0.5 with the target
  on_object    the box has IoU > 0.5 with some object of the scene
  target_hit   of the boxes on an object, the fraction on the target (chance: 1 / objects, ~0.2)
  (evaluate's MT-VG fields success_rate / object_hit_rate / target_given_object, same code)
  text_gap     Guesser loss (nats / target token, teacher-forced) with another example's prompt minus
               with its own: 0 for a Guesser that does not read the request
  image_gap    the same with another example's image

With model.region_heads the step's region metrics (region_word_acc, region_bin_err, region_target_acc,
losses; on the last training batch) are printed too.

Not the trainer (no input pipeline, checkpoints or schedule of a real run); a probe of learning speed.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from data_pipelines.records import RecordReader
from sinvig_jax import config_lib, optim
from sinvig_jax import tokenizer as tk
from sinvig_jax.evaluators import grounding
from sinvig_jax.evaluators.common import EvalData
from sinvig_jax.inference import make_grounder
from sinvig_jax.input_pipeline import REGION_KEYS, expand_record
from sinvig_jax.loading import resolve_turn_markers
from sinvig_jax.losses import cross_entropy
from sinvig_jax.models import build_model
from sinvig_jax.prompts import Task
from sinvig_jax.train import init_state, make_train_step

KEYS = ("image", "enc_tokens", "dec_inputs", "dec_targets", "task_id")


def with_attribute_labels(record):
    """Tabletop records: detection labels 'colour category' from the scene metadata."""
    objects = record.meta["scene"]["objects"]
    return dataclasses.replace(record, labels=[f"{o['colour']} {o['category']}" for o in objects])


def text_width(examples) -> int:
    return max(int((e["enc_tokens"] > 0).sum()) for e in examples)


def main(argv=None) -> dict:
    argv, overrides = config_lib.split_config_args(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/tabletop_tiny.py")
    p.add_argument("--steps", type=int, default=1200)
    p.add_argument("--train", type=int, default=7500, help="refer records to train on")
    p.add_argument("--eval", type=int, default=256, help="held-out refer records and val dialogues")
    p.add_argument("--eval_every", type=int, default=200)
    p.add_argument("--detection_attributes", action="store_true", help="detection labels 'colour category'")
    a = p.parse_args(argv)
    cfg = config_lib.config_from_cli(a.config, overrides)
    tok = tk.Tokenizer.load(cfg.tokenizer.path)
    resolve_turn_markers(cfg, tok)

    def only(*tasks):  # the config with only these tasks enabled (expand_record reads data.tasks)
        c = copy.deepcopy(cfg)
        c.data.tasks = {t.value: 1.0 for t in tasks}
        return c

    train_cfg, eval_cfg = only(Task.GUESSER, Task.DETECTION), only(Task.GUESSER)

    refer = RecordReader(os.path.join(cfg.data.dir, "refer.arrayrecord"))
    if len(refer) < a.train + a.eval:
        p.error(f"refer split has {len(refer)} records, fewer than --train {a.train} + --eval {a.eval}")
    t0 = time.perf_counter()
    examples = []
    for i in range(a.train):
        rec = refer[i]
        examples += expand_record(with_attribute_labels(rec) if a.detection_attributes else rec, tok, train_cfg,
                                  np.random.default_rng(i))
    width = text_width(examples)
    keys = KEYS + (REGION_KEYS if cfg.model.get("region_heads", False) else ())
    train = {k: np.stack([e[k] for e in examples]) for k in keys}
    train["enc_tokens"] = train["enc_tokens"][:, :width]

    evals = {}
    for name, reader, lo in (("refer", refer, a.train),
                             ("val", RecordReader(os.path.join(cfg.data.dir, "val.arrayrecord")), 0)):
        recs = [reader[i] for i in range(lo, min(len(reader), lo + a.eval))]
        exs = [expand_record(r, tok, eval_cfg, np.random.default_rng(i))[0] for i, r in enumerate(recs)]
        b = {k: np.stack([e[k] for e in exs]) for k in (*keys, "image_size")}
        b["enc_tokens"] = b["enc_tokens"][:, :text_width(exs)]
        evals[name] = (b, recs)
    print(f"{len(examples)} training examples (text width {width}) in {time.perf_counter() - t0:.1f} s", flush=True)

    model = build_model(cfg.model)
    tx, schedule = optim.make_optimizer(cfg.optim, a.steps)
    state = jax.jit(functools.partial(init_state, model, tx, cfg))(jax.random.key(cfg.seed))
    step_fn = jax.jit(make_train_step(model, tx, schedule, cfg), donate_argnums=0)
    grounder = make_grounder(model)

    @jax.jit
    def guesser_loss(variables, b):
        logits = model.apply(variables, b["image"], b["enc_tokens"], b["dec_inputs"])
        w = (b["dec_targets"] > 0).astype(jnp.float32)
        loss, _ = cross_entropy(logits, b["dec_targets"], w, 0.0)
        return (loss * w).sum() / w.sum()

    def evaluate(params) -> dict:
        v = {"params": params}
        out = {}
        for name, (b, recs) in evals.items():
            boxes = np.concatenate([grounder(v, {k: x[i:i + 64] for k, x in b.items()})
                                    for i in range(0, len(recs), 64)])
            found = grounding.summarize_boxes(boxes, EvalData(recs, split=name))
            tf = {k: b[k] for k in ("image", "enc_tokens", "dec_inputs", "dec_targets")}
            true = float(guesser_loss(v, tf))

            def shifted(key, tf=tf, true=true):  # the loss with `key` taken from the next example, minus true
                return float(guesser_loss(v, dict(tf, **{key: np.roll(tf[key], 1, 0)}))) - true

            out[name] = {"success": found["success_rate"], "on_object": found["object_hit_rate"],
                         "target_hit": found["target_given_object"],
                         "text_gap": shifted("enc_tokens"), "image_gap": shifted("image")}
        return out

    rng = np.random.default_rng(cfg.seed)
    t0, results = time.perf_counter(), {}
    for s in range(1, a.steps + 1):
        idx = rng.integers(0, len(examples), cfg.data.batch_size)
        state, m = step_fn(state, {k: v[idx] for k, v in train.items()})
        if s % a.eval_every == 0 or s == a.steps:
            results[s] = evaluate(state.params)
            rounded = {n: {k: (None if x is None else round(x, 3)) for k, x in r.items()}
                       for n, r in results[s].items()}
            print(json.dumps({"step": s, "wall_s": round(time.perf_counter() - t0, 1),
                              "loss": round(float(m["loss"]), 3),
                              **{k: round(float(v), 3) for k, v in m.items() if k.startswith("region_")},
                              **rounded}), flush=True)
    return results


if __name__ == "__main__":
    main()
