"""Training: `python -m sinvig_jax.train --config configs/X.py[:arg] --workdir DIR [--config.k=v ...]`.

One readable trainer (big_vision style). Sections: config & workdir, mesh, input, model, shardings,
optimiser & update step, checkpoints (automatic resume), evaluation, loop.

Parallelism: a `jax.make_mesh` mesh with axes (`data`, `fsdp`) from `config.mesh` (-1 = all remaining
devices). The batch is sharded over both axes; parameters and optimiser state are sharded over `fsdp`
by a shape rule (sinvig_jax/models/sharding.py) and replicated over `data`. Parameters are created by
`jax.jit(init, out_shardings=...)`, so full parameters never sit on one device. Each host feeds its own
slice of the global batch (`jax.make_array_from_process_local_data`). Several hosts: call with
`--multihost` (runs `jax.distributed.initialize()`, which reads the cluster from the environment or the
`--coordinator/--num_processes/--process_id` flags); see launch/multihost.sh.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import logging
import os
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from sinvig_jax import checkpoint as ckpt_lib
from sinvig_jax import cli, config_lib, optim, setup_cli_logging
from sinvig_jax.compile_cache import enable_compile_cache
from sinvig_jax.input_pipeline import REGION_KEYS, RELATION_KEYS, TASKS  # task_id in batches indexes TASKS
from sinvig_jax.loading import resolve_turn_markers
from sinvig_jax.metric_writers import MetricWriter
from sinvig_jax.models import build_model
from sinvig_jax.models.sharding import param_partition_specs
from sinvig_jax.prompts import Task
from sinvig_jax.tokenizer import BIN_OFFSET, NUM_BINS

log = logging.getLogger("sinvig_jax.train")


class NonFiniteLossError(RuntimeError):
    """A step whose loss, gradients or new state were not finite: the run stopped before saving it."""


def all_finite(tree: Any) -> jax.Array:
    """bool scalar: every floating value of `tree` is finite (True for a tree without any)."""
    checks = [jnp.isfinite(x).all() for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.stack(checks).all() if checks else jnp.bool_(True)


# --------------------------------------------------------------------------------------------------
# Mesh and shardings
# --------------------------------------------------------------------------------------------------
def make_mesh(mesh_config: ml_collections.ConfigDict, devices=None) -> jax.sharding.Mesh:
    devices = jax.devices() if devices is None else devices
    n = len(devices)
    data, fsdp = int(mesh_config.data), int(mesh_config.fsdp)
    if data == -1 and fsdp == -1:
        raise ValueError("mesh: at most one of data/fsdp may be -1")
    if data == -1:
        data = n // fsdp
    if fsdp == -1:
        fsdp = n // data
    if data * fsdp != n:
        raise ValueError(f"mesh data={data} x fsdp={fsdp} does not match {n} devices")
    # Auto axes: XLA propagates shardings from the annotated params and batch (no explicit-mode typing).
    return jax.make_mesh((data, fsdp), ("data", "fsdp"), devices=devices,
                         axis_types=(jax.sharding.AxisType.Auto,) * 2)


BATCH_AXES = ("data", "fsdp")


def batch_sharding(mesh) -> NamedSharding:
    return NamedSharding(mesh, P(BATCH_AXES))


# --------------------------------------------------------------------------------------------------
# Train state, loss and the update step
# --------------------------------------------------------------------------------------------------
@jax.tree_util.register_dataclass
@dataclasses.dataclass
class TrainState:
    step: jax.Array
    params: Any
    opt_state: Any
    batch_stats: Any  # {} unless the ResNet uses BatchNorm
    nonfinite: jax.Array  # count of skipped non-finite updates (checked on the host at log time)
    ema_params: Any = dataclasses.field(default_factory=dict)  # {} unless train.ema_decay > 0 (ema_decay_at)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def gaussian_bins(bins: jax.Array, num_bins: int, sigma: float, offset: int = 0) -> jax.Array:
    """[..., num_bins] normalised Gaussians (std `sigma` bins) centred on `bins - offset`."""
    ids = jnp.arange(num_bins)
    dist = jnp.exp(-0.5 * ((ids - (bins - offset)[..., None]) / sigma) ** 2)
    return dist / jnp.maximum(dist.sum(-1, keepdims=True), 1e-9)


def bin_soft_targets(targets: jax.Array, vocab: int, sigma: float) -> jax.Array:
    """Target distributions [B,T,V]: for location-token targets a Gaussian over neighbouring bins
    (std `sigma` bins), one-hot for every other token."""
    dist = gaussian_bins(targets, NUM_BINS, sigma, offset=BIN_OFFSET)
    dist = jnp.pad(dist, [(0, 0)] * (dist.ndim - 1) + [(BIN_OFFSET, vocab - BIN_OFFSET - NUM_BINS)])
    onehot = jax.nn.one_hot(targets, vocab, dtype=jnp.float32)
    target_is_bin = (targets >= BIN_OFFSET) & (targets < BIN_OFFSET + NUM_BINS)
    return jnp.where(target_is_bin[..., None], dist, onehot)


def cross_entropy(logits: jax.Array, targets: jax.Array, weights: jax.Array, label_smoothing: float,
                  bin_sigma: float = 0.0) -> tuple[jax.Array, jax.Array]:
    """Per-token smoothed cross-entropy and correctness (float32 [B,T] each).

    bin_sigma > 0 spreads each location-token target over neighbouring bins (a Gaussian of that std in
    bins), so a box a few bins off is penalised less than a wrong one; 0 is plain cross-entropy."""
    vocab = logits.shape[-1]
    if bin_sigma > 0:
        onehot = bin_soft_targets(targets, vocab, bin_sigma)
    else:
        onehot = jax.nn.one_hot(targets, vocab, dtype=jnp.float32)
    if label_smoothing > 0:
        onehot = onehot * (1.0 - label_smoothing) + label_smoothing / vocab
    loss = optax.softmax_cross_entropy(logits.astype(jnp.float32), onehot) * weights
    correct = (jnp.argmax(logits, -1) == targets).astype(jnp.float32) * weights
    return loss, correct


def bag_of_words_loss(logits: jax.Array, words: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per cell with words (`words` int32 [B,N,P], 0 = none), the cross-entropy of `logits` [B,N,V]
    against the uniform distribution over its word pieces, averaged over those cells; and how often
    the argmax is one of them."""
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), -1)  # [B,N,V]
    wmask = (words > 0).astype(jnp.float32)  # [B,N,P]
    picked = jnp.take_along_axis(logp, words, axis=-1) * wmask
    count = wmask.sum(-1)
    has_words = (count > 0).astype(jnp.float32)
    den = jnp.maximum(has_words.sum(), 1.0)
    loss = (-(picked.sum(-1) / jnp.maximum(count, 1.0)) * has_words).sum() / den
    top = jnp.argmax(logits, -1)[..., None]
    return loss, ((top == words).any(-1) * has_words).sum() / den


def relation_losses(rank_logits: jax.Array, near_logits: jax.Array, rank: jax.Array, near: jax.Array
                    ) -> dict[str, jax.Array]:
    """The relation head (EncoderDecoder.relation_logits) against `relation_targets` of the same cells:
    the rank cross-entropy (left and right) over the cells with an object and its accuracy; the
    bag-of-words loss of the near head over the cells that are nearest to something, and its accuracy."""
    rmask = (rank >= 0).astype(jnp.float32)  # [B,N,2]
    ce = optax.softmax_cross_entropy_with_integer_labels(rank_logits.astype(jnp.float32), jnp.maximum(rank, 0))
    den = jnp.maximum(rmask.sum(), 1.0)
    rank_acc = ((jnp.argmax(rank_logits, -1) == rank) * rmask).sum() / den
    near_loss, near_acc = bag_of_words_loss(near_logits, near)
    return {"rank_loss": (ce * rmask).sum() / den, "rank_acc": rank_acc, "near_loss": near_loss, "near_acc": near_acc}


def relation_cell_targets(batch: dict[str, jax.Array], cells: jax.Array | None) -> tuple[jax.Array, jax.Array]:
    """The relation head's targets (region_rank, region_near) on the cells the region heads score
    (`region_cell_targets`' cells; None: the whole grid); the cells it padded with are empty there,
    so their ranks are -1 and their near words 0 as well."""
    rank, near = batch["region_rank"], batch["region_near"]
    if cells is None:
        return rank, near
    keep = jnp.take_along_axis(occupied_cells(batch["region_words"], batch["region_bins"]), cells, axis=-1)[..., None]
    return (jnp.where(keep, jnp.take_along_axis(rank, cells[..., None], axis=1), -1),
            jnp.where(keep, jnp.take_along_axis(near, cells[..., None], axis=1), 0))


def region_losses(word_logits: jax.Array, bin_logits: jax.Array, target_logits: jax.Array, words: jax.Array,
                  bins: jax.Array, target_cell: jax.Array, bin_sigma: float) -> dict[str, jax.Array]:
    """Mean losses of the dense grounding heads (EncoderDecoder.region_logits) on `region_targets`.

    word: per cell with words, cross-entropy against the uniform distribution over its word
    pieces (a bag of words), averaged over those cells. box: per cell with an object, the
    location-bin cross-entropy of each coordinate (Gaussian soft targets of std `bin_sigma`
    bins when > 0), averaged over those cells' coordinates. target: per example with a
    `target_cell` (>= 0), cross-entropy of the pointer over the cells. Also the word-piece
    accuracy of the argmax, the mean absolute bin error of the argmax box, the pointer's
    accuracy and `target_n`, the number of examples with a pointer target (at 0 the target
    metrics are 0 and mean nothing: `region_log_row` leaves them out).
    """
    word_loss, word_acc = bag_of_words_loss(word_logits, words)
    num_bins = bin_logits.shape[-1]
    bmask = (bins >= 0).astype(jnp.float32)  # [B,N,4]
    t = jnp.maximum(bins, 0)
    if bin_sigma > 0:
        dist = gaussian_bins(t, num_bins, bin_sigma)
    else:
        dist = jax.nn.one_hot(t, num_bins, dtype=jnp.float32)
    box_ce = optax.softmax_cross_entropy(bin_logits.astype(jnp.float32), dist) * bmask
    denom = jnp.maximum(bmask.sum(), 1.0)
    bin_err = (jnp.abs(jnp.argmax(bin_logits, -1) - t) * bmask).sum() / denom
    tmask = (target_cell >= 0).astype(jnp.float32)
    tce = optax.softmax_cross_entropy_with_integer_labels(target_logits.astype(jnp.float32),
                                                          jnp.maximum(target_cell, 0))
    tden = jnp.maximum(tmask.sum(), 1.0)
    tacc = ((jnp.argmax(target_logits, -1) == target_cell) * tmask).sum() / tden
    return {"word_loss": word_loss, "box_loss": box_ce.sum() / denom, "target_loss": (tce * tmask).sum() / tden,
            "word_acc": word_acc, "bin_err": bin_err, "target_acc": tacc, "target_n": tmask.sum()}


def occupied_cells(words: jax.Array, bins: jax.Array) -> jax.Array:
    """bool [B,N]: the cells that hold an object (region words or bins)."""
    return (words > 0).any(-1) | (bins >= 0).any(-1)


def select_region_cells(words: jax.Array, bins: jax.Array, k: int
                        ) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """The first `k` cells of each example that hold an object (region words or bins), for the
    word and box heads, whose losses count those cells only: (cells int32 [B,k], their words
    [B,k,P] and bins [B,k,4], padding cells masked as empty; the fraction of occupied cells left out,
    0 when no example has more than k). Equal losses to the full grid when k covers every example's
    objects (the tabletop world has at most 7); train.region_cells sets k."""
    occupied = occupied_cells(words, bins)  # [B,N]
    cells = jnp.argsort(~occupied, axis=-1, stable=True)[:, :k].astype(jnp.int32)  # occupied first, in order
    keep = jnp.take_along_axis(occupied, cells, axis=-1)
    words_k = jnp.where(keep[..., None], jnp.take_along_axis(words, cells[..., None], axis=1), 0)
    bins_k = jnp.where(keep[..., None], jnp.take_along_axis(bins, cells[..., None], axis=1), -1)
    total = occupied.sum()
    dropped = (total - keep.sum()) / jnp.maximum(total, 1)
    return cells, words_k, bins_k, dropped.astype(jnp.float32)


def candidate_loss(cand_logits: jax.Array, cands: jax.Array) -> dict[str, jax.Array]:
    """The candidate head (EncoderDecoder.candidate_logits) against `region_cands` (1 candidate, 0 ruled
    out, -1 ignored): sigmoid cross-entropy averaged over the labelled cells, their accuracy at 0,
    the fraction of examples with labelled cells whose every cell is right, and `cand_n`, the number
    of labelled cells."""
    mask = (cands >= 0).astype(jnp.float32)
    labels = jnp.maximum(cands, 0).astype(jnp.float32)
    x = cand_logits.astype(jnp.float32)
    bce = optax.sigmoid_binary_cross_entropy(x, labels) * mask
    den = jnp.maximum(mask.sum(), 1.0)
    right = ((x > 0) == (labels > 0)).astype(jnp.float32) * mask
    rows = (mask.sum(-1) > 0).astype(jnp.float32)
    exact = ((right.sum(-1) == mask.sum(-1)).astype(jnp.float32) * rows).sum() / jnp.maximum(rows.sum(), 1.0)
    return {"cand_loss": bce.sum() / den, "cand_acc": right.sum() / den, "cand_exact": exact, "cand_n": mask.sum()}


def region_log_row(metrics: dict[str, Any]) -> dict[str, Any]:
    """The step's region metrics (the `region_*` keys of the train step's metrics, host values) as
    `train/...` log fields. A batch without pointer targets (detection, caption) or without
    candidate labels has no pointer or candidate metrics: they are left out of the row rather than
    logged as 0, so a curve's mean over logged steps is over the batches that measured them, as the
    per-task losses are. The counts (`region_target_n`, `region_cand_n`) themselves are not logged."""
    unmeasured = tuple(f"region_{kind}_" for kind in ("target", "cand") if metrics.get(f"region_{kind}_n") == 0)
    return {f"train/{k}": v for k, v in metrics.items()
            if k.startswith("region_") and not k.endswith("_n") and not (unmeasured and k.startswith(unmeasured))}


def task_sums(values: jax.Array, weights: jax.Array, task_id: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per-task sums of token values and of token weights: float32 [len(TASKS)] each."""
    onehot = jax.nn.one_hot(task_id, len(TASKS), dtype=jnp.float32)  # [B, K]
    return values.sum(-1) @ onehot, weights.sum(-1) @ onehot


def region_cell_targets(batch: dict[str, jax.Array], region_cells: int
                        ) -> tuple[jax.Array | None, jax.Array, jax.Array, jax.Array | None]:
    """The word and box heads' cells and targets for a batch: (cells int32 [B, K] or None for the whole
    grid, region words, region bins, the fraction of occupied cells left out or None), by
    `select_region_cells` when 0 < train.region_cells < the grid's cells."""
    words, bins = batch["region_words"], batch["region_bins"]
    if 0 < region_cells < words.shape[1]:
        return select_region_cells(words, bins, region_cells)
    return None, words, bins, None


def loss_terms(outputs: Any, batch: dict[str, jax.Array], region_words: jax.Array | None,
               region_bins: jax.Array | None, *, label_smoothing: float, bin_sigma: float, regions: bool,
               cand_head: bool, task_scale: jax.Array | None = None,
               relations: tuple[jax.Array, jax.Array] | None = None
               ) -> tuple[dict[str, jax.Array], jax.Array, jax.Array, dict[str, jax.Array]]:
    """The train step's loss terms from the model's outputs (the logits, or with `regions` the tuple of
    `forward_with_regions`): ({'token'[, 'word', 'box', 'target'[, 'cand'][, 'rank', 'near']]}
    unweighted means, per-token loss [B,T], per-token correctness [B,T], the region heads' metrics).
    `region_words` / `region_bins` are the targets of the cells the heads scored (`region_cell_targets`),
    `relations` (with model.relation_head) the relation head's on those cells (`relation_cell_targets`).
    `task_scale` ([len(TASKS)], `task_loss_scale`) multiplies each example's token losses by its task's
    weight in the 'token' term, still divided by the batch's token count; None = all 1."""
    targets = batch["dec_targets"]
    weights = (targets > 0).astype(jnp.float32)
    logits = outputs[0] if regions else outputs
    tok_loss, correct = cross_entropy(logits, targets, weights, label_smoothing, bin_sigma)
    scaled = tok_loss if task_scale is None else tok_loss * task_scale[batch["task_id"]][:, None]
    terms = {"token": scaled.sum() / jnp.maximum(weights.sum(), 1.0)}
    aux: dict[str, jax.Array] = {}
    if regions:  # dense grounding heads (EncoderDecoder.region_logits)
        aux = region_losses(*outputs[1:4], region_words, region_bins, batch["target_cell"], bin_sigma)
        terms.update(word=aux["word_loss"], box=aux["box_loss"], target=aux["target_loss"])
        if cand_head:
            aux.update(candidate_loss(outputs[4], batch["region_cands"]))
            terms["cand"] = aux["cand_loss"]
        if relations is not None:
            aux.update(relation_losses(*outputs[-2:], *relations))
            terms.update(rank=aux["rank_loss"], near=aux["near_loss"])
    return terms, tok_loss, correct, aux


def task_loss_scale(config: ml_collections.ConfigDict) -> np.ndarray | None:
    """`train.task_loss_weights` ({task: weight}, the others 1) as a float32 [len(TASKS)] array indexed
    by task_id, or None when empty."""
    given = dict(config.train.get("task_loss_weights", {}) or {})
    names = [str(t) for t in TASKS]
    unknown = sorted(set(given) - set(names))
    if unknown:
        raise ValueError(f"train.task_loss_weights: unknown task(s) {unknown}; expected some of {names}")
    if not given:
        return None
    bad = {k: v for k, v in given.items() if not (float(v) >= 0 and np.isfinite(float(v)))}
    if bad:
        raise ValueError(f"train.task_loss_weights must be finite and >= 0, got {bad}")
    return np.asarray([float(given.get(n, 1.0)) for n in names], np.float32)


# The region heads' terms and the train.* weight each one takes.
LOSS_TERM_WEIGHTS = {"word": "region_loss_weight", "box": "region_loss_weight", "target": "region_loss_weight",
                     "cand": "candidate_loss_weight", "rank": "relation_loss_weight", "near": "relation_loss_weight"}


def loss_hparams(config: ml_collections.ConfigDict) -> dict[str, np.ndarray]:
    """The loss's weights as float32 arrays, for the jitted step's `hp` beside `optim.hparams`:
    `loss_<term>` per region-head term of `LOSS_TERM_WEIGHTS` (scalars) and `task_scale` (`task_loss_scale`,
    ones where none is given). As step inputs rather than constants, a sweep over them shares compiled
    programs (the persistent cache) as a sweep over the rates does. Raises ValueError for a weight that
    is negative or not finite."""
    out: dict[str, np.ndarray] = {}
    for term, key in LOSS_TERM_WEIGHTS.items():
        w = float(config.train.get(key, 1.0))
        if not (np.isfinite(w) and w >= 0):
            raise ValueError(f"train.{key} must be finite and >= 0, got {w}")
        out[f"loss_{term}"] = np.float32(w)
    scale = task_loss_scale(config)
    out["task_scale"] = np.ones(len(TASKS), np.float32) if scale is None else scale
    return out


def ema_decay(config: ml_collections.ConfigDict) -> float:
    """`train.ema_decay` (0 = no moving average of the parameters), checked to lie in [0, 1)."""
    d = float(config.train.get("ema_decay", 0.0) or 0.0)
    if not 0.0 <= d < 1.0:
        raise ValueError(f"train.ema_decay must be in [0, 1) (0 = off), got {d}")
    return d


def ema_decay_at(decay: jax.Array, step: jax.Array) -> jax.Array:
    """The moving average's decay after `step` updates: min(decay, (1 + step) / (10 + step)), the warmup
    of TensorFlow's ExponentialMovingAverage(num_updates=...), so that the first updates' weights, far from
    the trained ones, do not linger in the average of a short run."""
    t = step.astype(jnp.float32)
    return jnp.minimum(decay, (1.0 + t) / (10.0 + t))


def make_train_step(model, tx: optax.GradientTransformation, schedule, config: ml_collections.ConfigDict):
    label_smoothing = float(config.train.label_smoothing)
    bin_sigma = float(config.train.get("bin_label_sigma", 0.0))
    seed = int(config.seed)
    regions = bool(config.model.get("region_heads", False))
    cand_head = regions and bool(config.model.get("candidate_head", False))
    rel_head = regions and bool(config.model.get("relation_head", False))
    region_cells = int(config.train.get("region_cells", 0))
    if region_cells < 0:
        raise ValueError(f"train.region_cells must be >= 0 (0 = every grid cell), got {region_cells}")
    # the loss: the token loss (each task's tokens scaled by task_scale) plus the weighted region heads'
    # terms (`loss_terms`); the weights are constants of the step unless `hp` brings them (loss_hparams)
    const_weights = loss_hparams(config)
    const_scale = task_loss_scale(config)  # None (all 1): no scaling in the constants' program
    const_scale = None if const_scale is None else jnp.asarray(const_scale)
    const_ema = ema_decay(config)  # > 0: the state carries ema_params (init_state), updated every step

    def train_step(state: TrainState, batch: dict[str, jax.Array], hp: dict[str, jax.Array] | None = None
                   ) -> tuple[TrainState, dict[str, jax.Array]]:
        # hp (optim.hparams as arrays, and loss_hparams if the caller adds them): the rates, the schedule's
        # numbers and the loss weights as inputs of the compiled step, not constants in it (one program
        # for a sweep's arms); None: those of `tx` / `schedule` / the config. hp["ema_decay"] likewise.
        tx_, schedule_ = (tx, schedule) if hp is None else optim.make_optimizer(config.optim, 0, hp)
        traced = hp is not None and "task_scale" in hp
        lw = hp if traced else const_weights
        term_weights = {"token": 1.0, **{t: lw[f"loss_{t}"] for t in LOSS_TERM_WEIGHTS}}
        task_scale = hp["task_scale"] if traced else const_scale

        rng = jax.random.fold_in(jax.random.key(seed + 1), state.step)
        weights = (batch["dec_targets"] > 0).astype(jnp.float32)
        cells, region_words, region_bins, dropped = (region_cell_targets(batch, region_cells) if regions
                                                     else (None, None, None, None))
        relations = relation_cell_targets(batch, cells) if rel_head else None

        def loss_fn(params):
            variables = {"params": params}
            mutable: list[str] | bool = False
            if state.batch_stats:
                variables["batch_stats"] = state.batch_stats
                mutable = ["batch_stats"]
            out = model.apply(variables, batch["image"], batch["enc_tokens"], batch["dec_inputs"], train=True,
                              rngs={"dropout": rng}, mutable=mutable,
                              **({"method": model.forward_with_regions, "region_cells": cells} if regions else {}))
            outputs, new_vars = out if mutable else (out, {})
            terms, tok_loss, correct, aux = loss_terms(
                outputs, batch, region_words, region_bins, label_smoothing=label_smoothing, bin_sigma=bin_sigma,
                regions=regions, cand_head=cand_head, task_scale=task_scale, relations=relations)
            loss = sum(term_weights[k] * v for k, v in terms.items())
            return loss, (tok_loss, correct, new_vars.get("batch_stats", state.batch_stats), aux)

        (loss, (tok_loss, correct, new_stats, aux)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params)
        grad_norm = optax.tree.norm(grads)
        updates, new_opt = tx_.update(grads, state.opt_state, state.params)
        new_params = optax.apply_updates(state.params, updates)
        # A step is applied only when its loss, gradients and new state are finite; the new parameters are
        # tested by their norm, so weights whose squares overflow (~1e19, e.g. from lr=1e30) count as
        # diverged too. Otherwise the old state is kept (every later checkpoint stays good), `nonfinite`
        # counts the step, and the host stops the run before its next save or log (`check_finite`).
        ok = (jnp.isfinite(loss) & jnp.isfinite(grad_norm) & jnp.isfinite(optax.tree.norm(new_params))
              & all_finite(new_opt) & all_finite(new_stats))
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old)  # noqa: E731
        new_params = keep(new_params, state.params)
        ema = state.ema_params
        if const_ema:  # a skipped (non-finite) step leaves the average as it was
            d = ema_decay_at(hp["ema_decay"] if hp is not None and "ema_decay" in hp else const_ema, state.step)
            d = jnp.where(ok, d, 1.0)
            ema = jax.tree.map(lambda e, p: (d * e.astype(jnp.float32) + (1 - d) * p.astype(jnp.float32)
                                             ).astype(e.dtype), ema, new_params)
        new_state = TrainState(step=state.step + 1, params=new_params,
                               opt_state=keep(new_opt, state.opt_state),
                               batch_stats=keep(new_stats, state.batch_stats),
                               nonfinite=state.nonfinite + (~ok).astype(jnp.int32), ema_params=ema)
        loss_k, w_k = task_sums(tok_loss, weights, batch["task_id"])
        corr_k, _ = task_sums(correct, weights, batch["task_id"])
        metrics = {"loss": loss, "accuracy": correct.sum() / jnp.maximum(weights.sum(), 1.0),
                   "grad_norm": grad_norm, "lr": schedule_(state.step),
                   "task_loss": loss_k, "task_correct": corr_k, "task_tokens": w_k,
                   **{f"region_{k}": v for k, v in aux.items()},
                   **({"region_cells_dropped": dropped} if dropped is not None else {})}
        return new_state, metrics

    return train_step


def init_state(model, tx, config: ml_collections.ConfigDict, rng: jax.Array) -> TrainState:
    from sinvig_jax.models.encdec import init_variables

    variables = init_variables(model, rng)
    params = variables["params"]
    # the moving average starts at the initial weights (its warmup, ema_decay_at, soon forgets them)
    ema = jax.tree.map(jnp.copy, params) if ema_decay(config) else {}
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params),
                      batch_stats=variables.get("batch_stats", {}), nonfinite=jnp.zeros((), jnp.int32),
                      ema_params=ema)


def warm_start(state: TrainState, path: str, shardings: TrainState) -> TrainState:
    """`state` with its params (and batch_stats) replaced by those of the checkpoint at `path` (a workdir,
    its latest step; or a step directory), placed with `shardings`; step, optimiser state and the rest
    stay as initialised. This is `train.init_from`: fine-tuning from a pretrained model, or the next
    self-evolution round from the last. Raises ValueError naming every parameter that is missing,
    unexpected or of another shape."""
    _, variables, step = ckpt_lib.load_for_inference(path)
    keystr = jax.tree_util.keystr
    loaded = {}
    for name, ours in (("params", state.params), ("batch_stats", state.batch_stats)):
        want = {keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(ours)[0]}
        got = {keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(variables.get(name, {}))[0]}
        missing, unexpected = sorted(set(want) - set(got)), sorted(set(got) - set(want))
        shapes = [f"{k}: {tuple(np.shape(got[k]))} vs {tuple(want[k].shape)}" for k in sorted(set(want) & set(got))
                  if tuple(np.shape(got[k])) != tuple(want[k].shape)]
        if missing or unexpected or shapes:
            raise ValueError(f"train.init_from={path!r} (step {step}): its {name} do not fit this model: "
                             f"missing {missing[:8]}{' ...' if len(missing) > 8 else ''}, unexpected "
                             f"{unexpected[:8]}{' ...' if len(unexpected) > 8 else ''}, other shapes "
                             f"(checkpoint vs model) {shapes[:8]}")
        # the checkpoint's values in our tree, dtypes and shardings
        loaded[name] = jax.tree_util.tree_map_with_path(
            lambda k, old, sh, got=got: jax.device_put(np.asarray(got[keystr(k)], old.dtype), sh),
            ours, getattr(shardings, name))
    log.info("initialised params from %s (step %d); optimiser state and step start fresh", path, step)
    ema = jax.tree.map(jnp.copy, loaded["params"]) if state.ema_params else {}
    return dataclasses.replace(state, params=loaded["params"], batch_stats=loaded["batch_stats"], ema_params=ema)


def state_shardings(abstract_state: TrainState, mesh) -> TrainState:
    """Params and optimiser moments sharded over `fsdp` by shape; scalars replicated."""
    specs = param_partition_specs(abstract_state, mesh, axis_name="fsdp")
    return jax.tree.map(lambda s: NamedSharding(mesh, s), specs)


# --------------------------------------------------------------------------------------------------
# Evaluation on val: teacher-forced token accuracy per task, and Guesser success with greedy decoding
# --------------------------------------------------------------------------------------------------
def make_eval_step(model):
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


# --------------------------------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------------------------------
def check_resumable(saved: dict[str, Any], config: ml_collections.ConfigDict, workdir: str, step: int) -> None:
    """Raises ValueError when the workdir's checkpoint was trained with another model config.

    Resuming restores the parameters into this config's model, so a changed `model` field (a width,
    a head, the image size) would either fail deep inside the checkpoint library or, for fields that
    leave the shapes alone, silently continue a different model. Fields present in only one of the
    two (a config from an older version) are not compared. Nor is another optimiser (`optim.name`):
    its state has another structure, nor a moving average turned on or off (`train.ema_decay` 0 against
    > 0). Other sections (steps, data, the optimiser's settings) may change
    between runs, e.g. a longer schedule; the data's files may not (`TrainIterator.set_state` refuses
    a saved position on other files)."""
    name_then, name_now = saved.get("optim", {}).get("name"), config.optim.get("name")
    if name_then is not None and name_then != name_now:
        raise ValueError(f"workdir {workdir!r} holds a checkpoint (step {step}) trained with optim.name="
                         f"{name_then!r}, whose state does not fit optim.name={name_now!r}; resume it with "
                         f"--config.optim.name={name_then} or start a new --workdir (train.init_from= starts "
                         f"from its weights with a fresh optimiser)")
    ema_then, ema_now = float(saved.get("train", {}).get("ema_decay", 0.0) or 0.0), ema_decay(config)
    if bool(ema_then) != bool(ema_now):  # another decay > 0 is fine (a step input); on / off is another state
        raise ValueError(f"workdir {workdir!r} holds a checkpoint (step {step}) trained with train.ema_decay="
                         f"{ema_then}, whose state {'holds a' if ema_then else 'has no'} moving average of the "
                         f"parameters, and train.ema_decay={ema_now} {'needs' if ema_now else 'has no place for'} "
                         f"one; resume it with --config.train.ema_decay={ema_then} or start a new --workdir "
                         f"(train.init_from= starts from its weights)")
    now = json.loads(config.model.to_json_best_effort())
    before = saved.get("model", {})
    diff = {k: (before[k], now[k]) for k in sorted(set(before) & set(now)) if before[k] != now[k]}
    if diff:
        fields = ", ".join(f"model.{k}: {a!r} there, {b!r} now" for k, (a, b) in diff.items())
        raise ValueError(f"workdir {workdir!r} holds a checkpoint (step {step}) of another model ({fields}); "
                         f"resume it with its own config or start a new --workdir (train.init_from= starts "
                         f"from its weights where the shapes fit)")


# train.time_budget_s: the costs assumed for an eval and a checkpoint until the run has measured one
BUDGET_EVAL_GUESS_S = 30.0
BUDGET_CKPT_GUESS_S = 5.0


def process0_value(x: int) -> int:
    """`x` as process 0 has it, in every process (one collective; `x` itself in a single process)."""
    if jax.process_count() == 1:
        return int(x)
    from jax.experimental import multihost_utils

    return int(multihost_utils.broadcast_one_to_all(np.int32(x)))


def _multiples(after: int, upto: int, every: int) -> int:
    """How many multiples of `every` lie in (after, upto]."""
    return upto // every - after // every if every > 0 else 0


def budget_total_steps(step: int, elapsed_s: float, budget_s: float, step_s: float, *, max_steps: int,
                       eval_every: int = 0, eval_s: float = 0.0, ckpt_every: int = 0, ckpt_s: float = 0.0) -> int:
    """The run's length under `train.time_budget_s`: the largest total in [step, max_steps] for which
    the steps left (at `step_s` each), the evals (every `eval_every` steps and at the end, `eval_s`
    each) and the checkpoints (every `ckpt_every` steps and at the end, `ckpt_s` each) end within
    `budget_s` of the run's start, `elapsed_s` of it being gone at `step`. `step` itself when nothing
    more fits (the run then ends there, with its final eval and checkpoint)."""
    if step_s <= 0:
        raise ValueError(f"step_s must be > 0, got {step_s}")

    def fits(total: int) -> bool:
        evals = (_multiples(step, total, eval_every) + (total % eval_every != 0)) if eval_every else 0
        ckpts = _multiples(step, total, ckpt_every) + (not ckpt_every or total % ckpt_every != 0)
        return elapsed_s + (total - step) * step_s + evals * eval_s + ckpts * ckpt_s <= budget_s

    lo, hi = step, max(step, max_steps)  # the cost only grows with the total: bisect for the last fit
    while lo < hi:
        mid = (lo + hi + 1) // 2
        lo, hi = (mid, hi) if fits(mid) else (lo, mid - 1)
    return lo


def intervals(config: ml_collections.ConfigDict) -> tuple[int, int]:
    """(train.log_every, train.ckpt_every): steps between log rows and between checkpoints, 0 = none but
    the last step's (as eval_every 0 is no eval). ValueError naming the key for a negative one."""
    out = []
    for key in ("log_every", "ckpt_every"):
        v = config.train.get(key, 0)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or int(v) != v or v < 0:
            raise ValueError(f"train.{key} must be a whole number of steps >= 0 (0 = only at the last step), "
                             f"got {v!r}")
        out.append(int(v))
    return out[0], out[1]


def check_finite(state: TrainState, before: int, step: int, ckpt: ckpt_lib.Checkpointer,
                 metrics: dict[str, Any] | None = None) -> None:
    """Raises NonFiniteLossError when a step of this run was skipped as non-finite (the train step kept the
    state from before it; `before` is the count the resumed checkpoint holds) or the logged loss is not
    finite. Called before every save and log row, so no skipped step's state is saved and the last
    checkpoint is the last good state."""
    skipped = int(jax.device_get(state.nonfinite)) - before
    if skipped <= 0 and (metrics is None or np.isfinite(metrics["loss"])):
        return
    ckpt.wait()
    latest = ckpt.latest_step()
    kept = (f"the last checkpoint (step {latest}) is intact and resumes" if latest is not None
            else "no checkpoint was written")
    seen = "" if metrics is None else f"; at step {step} loss={metrics['loss']}, grad_norm={metrics['grad_norm']}"
    raise NonFiniteLossError(f"non-finite loss, gradient or update at or before step {step} ({max(skipped, 1)} "
                             f"step(s) skipped{seen}): nothing after it was applied or saved, {kept}. Lower "
                             "optim.lr or check the data")


def train(config: ml_collections.ConfigDict, workdir: str, *, stop_after: int | None = None) -> dict[str, Any]:
    """Trains (or resumes) in `workdir`; returns the final metrics. `stop_after` ends early at that step
    (tests use it to simulate an interrupted run). Called from a script, keep the call under
    `if __name__ == "__main__":`: with data.num_workers > 0 grain's workers are spawned processes that
    import the main module, and an unguarded call would start a training run in each of them."""
    from sinvig_jax import input_pipeline
    from sinvig_jax.inference import make_grounder
    from sinvig_jax.tokenizer import Tokenizer

    t_begin = time.perf_counter()  # train.time_budget_s counts from here
    budget = float(config.train.get("time_budget_s", 0.0) or 0.0)
    if budget < 0:
        raise ValueError(f"train.time_budget_s must be >= 0 s (0 = off), got {budget}")
    log_every, ckpt_every = intervals(config)
    os.makedirs(workdir, exist_ok=True)
    is_main = jax.process_index() == 0
    if config.train.get("compile_cache"):
        log.info("persistent compilation cache: %s", enable_compile_cache(str(config.train.compile_cache)))

    # -- mesh ------------------------------------------------------------------------------------
    mesh = make_mesh(config.mesh)
    if config.data.batch_size % mesh.size:
        raise ValueError(f"data.batch_size {config.data.batch_size} is not divisible by {mesh.size} devices")
    log.info("mesh %s over %d devices, %d processes", dict(mesh.shape), mesh.size, jax.process_count())

    # -- tokenizer and input -----------------------------------------------------------------------
    tokenizer = Tokenizer.load(config.tokenizer.path)
    if tokenizer.vocab_size > config.model.vocab_size:
        raise ValueError(f"tokenizer has {tokenizer.vocab_size} ids but model.vocab_size is {config.model.vocab_size}")
    resolve_turn_markers(config, tokenizer)
    train_iter = input_pipeline.make_train_iterator(config, tokenizer)

    # -- model, optimiser, shardings -----------------------------------------------------------------
    model = build_model(config.model)
    total_steps = max_steps = int(config.train.total_steps)
    tx, schedule = optim.make_optimizer(config.optim, total_steps)
    init_fn = functools.partial(init_state, model, tx, config)
    abstract = jax.eval_shape(init_fn, jax.random.key(config.seed))
    shardings = state_shardings(abstract, mesh)
    bsharding = batch_sharding(mesh)
    batch_keys = ("image", "enc_tokens", "dec_inputs", "dec_targets", "task_id") + (
        REGION_KEYS if config.model.get("region_heads", False) else ()) + (
        RELATION_KEYS if config.model.get("region_heads", False) and config.model.get("relation_head", False) else ())

    # -- checkpoints: resume automatically -------------------------------------------------------------
    ckpt = ckpt_lib.Checkpointer(workdir, keep=config.train.keep_ckpts,
                                 best_metric=config.train.best_metric or None)
    start = ckpt.latest_step()
    budget_fixed = False  # a resumed run keeps the length its budget set (see train.time_budget_s)
    if start is not None:
        saved = ckpt.saved_config(start)
        check_resumable(saved, config, workdir, start)
        if budget:
            total_steps = min(max_steps, int(saved.get("train", {}).get("total_steps", max_steps)))
            budget_fixed = True
            log.info("time budget: resuming with the checkpoint's run length, %d steps", total_steps)
        abstract_sharded = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
                                        abstract, shardings)
        target = abstract_sharded.as_dict()
        if "ema_decay" not in saved.get("train", {}):  # a checkpoint from before train.ema_decay: no such entry
            target.pop("ema_params")  # (check_resumable refused it with the average on)
        restored, data_state = ckpt.restore(start, target)
        state = TrainState(**restored)
        train_iter.set_state(data_state)
        log.info("resumed from step %d", start)
    else:
        state = jax.jit(init_fn, out_shardings=shardings)(jax.random.key(config.seed))
        start = 0
        if config.train.get("init_from"):
            state = warm_start(state, config.train.init_from, shardings)
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(abstract.params))
    log.info("model %s: %.2fM parameters", config.model.get("variant", ""), n_params / 1e6)

    replicated = NamedSharding(mesh, P())
    ema = ema_decay(config)
    ema_on = bool(ema)
    # the loss weights (loss_hparams) and the moving average's decay: inputs of the step beside optim.hparams
    step_inputs = loss_hparams(config) | ({"ema_decay": np.float32(ema)} if ema_on else {})

    def run_hparams(total: int) -> dict[str, jax.Array]:
        """optim.hparams for a run of `total` steps (the warmup of train.total_steps), the loss weights and
        the average's decay, as replicated arrays: the compiled step takes them as inputs, so a length a time
        budget sets, or another rate, weight or decay, compiles nothing."""
        h = optim.hparams(config.optim, total, warmup_of=max_steps) | step_inputs
        return {k: jax.make_array_from_callback(np.shape(v), replicated, lambda i, v=v: np.asarray(v)[i])
                for k, v in h.items()}

    hp = run_hparams(total_steps)
    train_step = jax.jit(make_train_step(model, tx, schedule, config),
                         in_shardings=(shardings, bsharding, replicated), out_shardings=(shardings, None),
                         donate_argnums=0)

    # -- evaluation -------------------------------------------------------------------------------
    eval_every = int(config.train.eval_every)
    if eval_every and config.data.val:
        tok_batches = input_pipeline.make_eval_batches(
            config, tokenizer, config.data.val, tasks=[t.value for t in TASKS if t != Task.CAPTION],
            max_examples=config.train.eval_batches * config.data.batch_size)
        val_batches = input_pipeline.make_eval_batches(
            config, tokenizer, config.data.val, tasks=[Task.GUESSER.value],
            max_examples=config.train.eval_batches * config.data.batch_size)
        eval_step = jax.jit(make_eval_step(model))
        grounder = make_grounder(model)
    else:
        eval_every = 0

    def run_eval(state) -> dict[str, float]:
        """val/* of the model a checkpoint serves (the moving average when train.ema_decay > 0), and then
        val_raw/* of the trained weights themselves, which say what the average adds."""
        stats = {"batch_stats": state.batch_stats} if state.batch_stats else {}
        out = evaluate_val({"params": state.ema_params if ema_on else state.params, **stats}, eval_step, grounder,
                           val_batches, tok_batches)
        if ema_on:
            raw = evaluate_val({"params": state.params, **stats}, eval_step, grounder, val_batches, tok_batches)
            out |= {k.replace("val/", "val_raw/", 1): v for k, v in raw.items()}
        return out

    # -- loop -------------------------------------------------------------------------------------
    # rows of steps after the checkpoint resumed from were written by a run that died before saving them:
    # dropped, so the resumed run's rows are the only ones of those steps
    writer = MetricWriter(workdir, enabled=is_main, resume_step=start)
    nonfinite_before = int(jax.device_get(state.nonfinite))  # skipped steps the checkpoint already counted
    from tqdm import tqdm

    def ends(total: int) -> int:
        return total if stop_after is None else min(total, stop_after)

    end = ends(total_steps)
    bar = tqdm(total=total_steps, initial=start, desc="train", unit="step", disable=not is_main,
               dynamic_ncols=True, mininterval=2.0)
    # time budget: the pace of recent log windows (steps only) and the measured eval / checkpoint costs
    paces: list[float] = []
    eval_s, ckpt_s = [], []
    last: dict[str, Any] = {}
    t_log, n_log = time.perf_counter(), 0
    # Length-bucketed batches (data.length_buckets) vary in text width: jit compiles once per
    # (encoder, decoder) width. Each first step of a width is timed on its own (compile + one step),
    # added to compile_s and kept out of step_time_s / examples_per_s.
    compiled: dict[tuple[int, int], float] = {}
    compile_s = None
    global_bs = config.data.batch_size
    step = start
    try:
        while step < end:
            step += 1
            local = next(train_iter)
            batch = {k: jax.make_array_from_process_local_data(bsharding, v) for k, v in local.items()
                     if k in batch_keys}
            widths = (local["enc_tokens"].shape[1], local["dec_inputs"].shape[1])
            new_shape = widths not in compiled
            if new_shape and compiled:
                jax.block_until_ready(state)  # the steps already queued count as training time
            t0 = time.perf_counter()
            state, metrics = train_step(state, batch, hp)
            if new_shape:
                jax.block_until_ready(metrics["loss"])
                compiled[widths] = dt = time.perf_counter() - t0
                compile_s = sum(compiled.values())
                writer.write(step, {"compile_s": compile_s, "compiled_shapes": len(compiled)})
                if len(compiled) == 1:  # the first step: also drop the input pipeline's warm-up
                    t_log, n_log = time.perf_counter(), 0
                else:
                    t_log += dt
                    log.info("step %d: compiled the train step for text widths %s in %.1f s (%d shapes)",
                             step, widths, dt, len(compiled))
            else:
                n_log += 1
            bar.update(1)
            if (log_every and step % log_every == 0) or step == end:
                m = jax.device_get(metrics)
                check_finite(state, nonfinite_before, step, ckpt, m)
                dt = time.perf_counter() - t_log
                row = {k: m[k] for k in ("loss", "accuracy", "grad_norm", "lr")}
                row.update(region_log_row(m))
                if n_log:
                    row.update(step_time_s=dt / n_log, examples_per_s=n_log * global_bs / dt)
                if budget and not budget_fixed and n_log:
                    paces.append(dt / n_log)
                    elapsed = time.perf_counter() - t_begin
                    total = budget_total_steps(
                        step, elapsed, budget, float(np.median(paces[-8:])),
                        max_steps=max_steps, eval_every=eval_every,
                        eval_s=float(np.mean(eval_s)) if eval_s else BUDGET_EVAL_GUESS_S,
                        ckpt_every=ckpt_every,
                        ckpt_s=float(np.mean(ckpt_s)) if ckpt_s else BUDGET_CKPT_GUESS_S)
                    total = process0_value(total)  # every process must run the same steps
                    if total != total_steps:
                        if len(paces) == 1:
                            log.info("time budget %.0f s: %.0f s gone at step %d, %.3f s a step: %d steps "
                                     "(train.total_steps %d)", budget, elapsed, step,
                                     paces[-1], total, max_steps)
                        total_steps, hp = total, run_hparams(total)
                        end = ends(total_steps)
                        bar.total = total_steps
                        bar.refresh()
                    row["total_steps"] = total_steps
                for k, task in enumerate(TASKS):
                    if m["task_tokens"][k] > 0:
                        row[f"train/{task.value}_loss"] = m["task_loss"][k] / m["task_tokens"][k]
                        row[f"train/{task.value}_acc"] = m["task_correct"][k] / m["task_tokens"][k]
                writer.write(step, row)
                bar.set_postfix(loss=f"{m['loss']:.3f}", acc=f"{m['accuracy']:.3f}")
                last.update(row)
                t_log, n_log = time.perf_counter(), 0
            eval_metrics = None
            if eval_every and (step % eval_every == 0 or step == total_steps):
                t_eval = time.perf_counter()
                eval_metrics = run_eval(state)
                eval_s.append(time.perf_counter() - t_eval)
                writer.write(step, {**eval_metrics, "eval_time_s": eval_s[-1]})
                last.update(eval_metrics)
                log.info("step %d: %s", step, eval_metrics)
                t_log, n_log = time.perf_counter(), 0
            if (ckpt_every and step % ckpt_every == 0) or step == end:
                check_finite(state, nonfinite_before, step, ckpt)  # never save a skipped step's state
                t_ckpt = time.perf_counter()
                run_config = config
                if total_steps != max_steps:  # the length a budget set, for a resumed run to keep
                    run_config = config.copy_and_resolve_references()
                    run_config.train.total_steps = total_steps
                ckpt.save(step, state.as_dict(), train_iter.get_state(), run_config, metrics=eval_metrics)
                ckpt_s.append(time.perf_counter() - t_ckpt)
                t_log += ckpt_s[-1]  # not step time
    finally:
        bar.close()
        train_iter.close()  # stops grain's worker processes and frees their shared-memory batches
        ckpt.close()
        writer.close()
    last["compile_s"] = compile_s
    last["compiled_shapes"] = len(compiled)
    last["step"] = end
    last["total_steps"] = total_steps
    if budget:
        log.info("time budget %.0f s: ended at step %d after %.0f s", budget, end, time.perf_counter() - t_begin)
    return last


def initialize_multihost(coordinator: str | None = None, num_processes: int | None = None,
                         process_id: int | None = None) -> None:
    """`jax.distributed.initialize` (None: from the cluster's environment), with gloo as the CPU
    backend's cross-process collectives, without which CPU processes cannot all-reduce (GPU and TPU
    devices bring their own; the setting is then unused)."""
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id)


def main(argv=None) -> int:
    argv, overrides = config_lib.split_config_args(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="python -m sinvig_jax.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, help="configs/X.py[:arg]; override fields with --config.a.b=value")
    p.add_argument("--workdir", required=True, help="checkpoints, metrics.jsonl and tensorboard/ go here; "
                                                    "an existing workdir is resumed")
    p.add_argument("--stop_after", type=int, default=None, metavar="STEP",
                   help="stop at this step with a checkpoint (the schedule stays the config's: rerun "
                        "without it to continue)")
    p.add_argument("--multihost", action="store_true", help="call jax.distributed.initialize() first")
    p.add_argument("--coordinator", default=None, help="host:port of process 0 (with --multihost)")
    p.add_argument("--num_processes", type=int, default=None)
    p.add_argument("--process_id", type=int, default=None)
    cli.add_debug_flag(p)
    a = p.parse_args(argv)
    if a.stop_after is not None and a.stop_after < 1:
        p.error(f"--stop_after must be a step >= 1, got {a.stop_after}")

    def run() -> None:
        config = config_lib.config_from_cli(a.config, overrides)
        setup_cli_logging()
        if a.multihost:
            initialize_multihost(a.coordinator, a.num_processes, a.process_id)
        final = train(config, a.workdir, stop_after=a.stop_after)
        print({k: round(float(v), 4) for k, v in final.items() if v is not None})

    return cli.run(run, debug=a.debug, user_errors=cli.USER_ERRORS + (NonFiniteLossError,))


if __name__ == "__main__":
    from sinvig_jax.malloc import reexec_with_tunables

    reexec_with_tunables()  # once, with glibc settings that keep XLA's freed buffers (malloc.py)
    raise SystemExit(main())
