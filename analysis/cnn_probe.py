"""CNN probe: how fast the model's ResNet alone learns what is in each image-grid cell.

  python -m analysis.cnn_probe --steps 800                      # the tabletop_tiny ResNet (64 px, 4x4 grid)
  python -m analysis.cnn_probe --steps 800 --stages 2           # 8x8 grid
  python -m analysis.cnn_probe --steps 800 --image_size 96      # 6x6 grid (the config's size now)
  python -m analysis.cnn_probe --steps 800 --groups 4           # GroupNorm with 4 groups

Trains the ResNet (depth 18, --width, --stages, GroupNorm with at most --groups groups) with a per-cell
head (Dense 128 + GELU, then a colour-word classifier, an 8-way category classifier and four 1000-way
location-bin classifiers) on the first --records records of the tabletop `refer` split, targets from
`input_pipeline.region_targets` (the object whose box centre is in the cell; the category by the same
rule, `cell_categories`), AdamW --lr, batch 32, Gaussian bin targets of std 10 bins. Every 100 steps
it prints the colour and category accuracy and the mean absolute bin error (of 1000 bins across the
image), on the training batch and on the --heldout records that follow the training ones. No
transformer and no language: it separates "the image features carry the objects" from "the model
binds the request to them" (analysis/grounding_probe.py).
"""

from __future__ import annotations

import argparse
import os
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from data_pipelines.records import RecordReader
from data_pipelines.tabletop.vocab import CATEGORIES
from sinvig_jax import tokenizer as tk
from sinvig_jax.images import preprocess_image
from sinvig_jax.input_pipeline import cell_objects, region_targets
from sinvig_jax.models.resnet import ResNet, resnet_stride


class CellProbe(nn.Module):
    width: int
    stages: int
    vocab: int
    groups: int = 32

    @nn.compact
    def __call__(self, x):
        f = ResNet(18, self.width, self.stages, groups=self.groups)(x, train=True)
        b, h, w, _ = f.shape
        hid = nn.gelu(nn.Dense(128)(f.reshape(b, h * w, -1)))
        return (nn.Dense(self.vocab)(hid), nn.Dense(len(CATEGORIES) + 1)(hid),
                nn.Dense(4 * 1000)(hid).reshape(b, h * w, 4, 1000))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="data/tabletop")
    p.add_argument("--tokenizer", default="data/tabletop/tokenizer.model")
    p.add_argument("--records", type=int, default=3000)
    p.add_argument("--steps", type=int, default=800)
    p.add_argument("--image_size", type=int, default=64)
    p.add_argument("--stages", type=int, default=3)
    p.add_argument("--width", type=int, default=16)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--groups", type=int, default=32, help="GroupNorm groups at most (gcd with the channels)")
    p.add_argument("--heldout", type=int, default=500, help="records after --records, scored every 100 steps")
    a = p.parse_args(argv)
    tok = tk.Tokenizer.load(a.tokenizer)
    grid = a.image_size // resnet_stride(a.stages)
    reader = RecordReader(os.path.join(a.data, "refer.arrayrecord"))
    recs = [reader[i] for i in range(min(a.records + a.heldout, len(reader)))]
    images = np.stack([preprocess_image(r.image, a.image_size) for r in recs])
    targets = [region_targets(r, tok, grid) for r in recs]
    colour = np.stack([t["region_words"][:, 0] for t in targets])  # first piece: the colour word
    category = np.stack([cell_categories(r, grid) for r in recs])
    bins = np.stack([t["region_bins"] for t in targets])
    n_train = min(a.records, len(recs) - 1)
    held = np.arange(n_train, len(recs))

    model = CellProbe(a.width, a.stages, tok.vocab_size, a.groups)
    params = model.init(jax.random.key(0), images[:2])["params"]
    tx = optax.adamw(a.lr)
    opt = tx.init(params)
    kernel = jnp.arange(1000)

    def loss_fn(params, x, c, k, b):
        word_logits, cat_logits, bin_logits = model.apply({"params": params}, x)
        has = c > 0
        word = (optax.softmax_cross_entropy_with_integer_labels(word_logits, c) * has).sum() / has.sum()
        cat = (optax.softmax_cross_entropy_with_integer_labels(cat_logits, k) * has).sum() / has.sum()
        on = b >= 0
        dist = jnp.exp(-0.5 * ((kernel - jnp.maximum(b, 0)[..., None]) / 10.0) ** 2)
        box = (optax.softmax_cross_entropy(bin_logits, dist / dist.sum(-1, keepdims=True)) * on).sum() / on.sum()
        acc = ((word_logits.argmax(-1) == c) * has).sum() / has.sum()
        cat_acc = ((cat_logits.argmax(-1) == k) * has).sum() / has.sum()
        err = (jnp.abs(bin_logits.argmax(-1) - jnp.maximum(b, 0)) * on).sum() / on.sum()
        return word + cat + box, (acc, cat_acc, err)

    @jax.jit
    def step(params, opt, x, c, k, b):
        (loss, aux), g = jax.value_and_grad(loss_fn, has_aux=True)(params, x, c, k, b)
        updates, opt = tx.update(g, opt, params)
        return optax.apply_updates(params, updates), opt, loss, aux

    score = jax.jit(lambda params, x, c, k, b: loss_fn(params, x, c, k, b)[1])

    def heldout(params):
        out = np.array([score(params, images[j], colour[j], category[j], bins[j])
                        for j in np.array_split(held, max(1, len(held) // 32))])
        return out.mean(0)

    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for s in range(1, a.steps + 1):
        i = rng.integers(0, n_train, 32)
        params, opt, loss, (acc, cat_acc, err) = step(params, opt, images[i], colour[i], category[i], bins[i])
        if s % 100 == 0 or s == a.steps:
            h = heldout(params)
            print(f"step {s}  {time.perf_counter() - t0:.0f} s  loss {float(loss):.3f}  train batch: colour acc "
                  f"{float(acc):.3f}  category acc {float(cat_acc):.3f}  bin error {float(err):.1f} | "
                  f"held-out: colour {h[0]:.3f}  category {h[1]:.3f}  bin error {h[2]:.1f}", flush=True)


def cell_categories(record, grid: int) -> np.ndarray:
    """Per-cell category index (1-based; 0 = no object), for the objects `cell_objects` assigns."""
    names = list(CATEGORIES)
    objects = record.meta["scene"]["objects"]
    return np.asarray([names.index(objects[i]["category"]) + 1 if i >= 0 else 0
                       for i in cell_objects(record, grid)], np.int32)


if __name__ == "__main__":
    main()
