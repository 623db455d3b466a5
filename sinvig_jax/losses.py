"""The training losses: the token cross-entropy and the grounding heads' targets and losses.

The trainer's update step (sinvig_jax/train.py) calls `loss_terms` on the model's outputs and weighs its
terms by `LOSS_TERM_WEIGHTS` (the `train.*_loss_weight` fields, step inputs through `loss_hparams`);
this module holds every loss and every head's targets, so the step itself holds none. The dense
grounding heads (EncoderDecoder.region_logits, candidate_logits, relation_logits) score the cells that
`region_cell_targets` picks, against the targets the input pipeline builds (`region_targets`,
`relation_targets`).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from sinvig_jax.input_pipeline import TASKS  # task_id in batches indexes TASKS
from sinvig_jax.tokenizer import BIN_OFFSET, NUM_BINS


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
               cand_head: bool, relations: tuple[jax.Array, jax.Array] | None = None
               ) -> tuple[dict[str, jax.Array], jax.Array, jax.Array, dict[str, jax.Array]]:
    """The train step's loss terms from the model's outputs (the logits, or with `regions` the tuple of
    `forward_with_regions`): ({'token'[, 'word', 'box', 'target'[, 'cand'][, 'rank', 'near']]}
    unweighted means, per-token loss [B,T], per-token correctness [B,T], the region heads' metrics).
    `region_words` / `region_bins` are the targets of the cells the heads scored (`region_cell_targets`),
    `relations` (with model.relation_head) the relation head's on those cells (`relation_cell_targets`)."""
    targets = batch["dec_targets"]
    weights = (targets > 0).astype(jnp.float32)
    logits = outputs[0] if regions else outputs
    tok_loss, correct = cross_entropy(logits, targets, weights, label_smoothing, bin_sigma)
    terms = {"token": tok_loss.sum() / jnp.maximum(weights.sum(), 1.0)}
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


# The region heads' terms and the train.* weight each one takes.
LOSS_TERM_WEIGHTS = {"word": "region_loss_weight", "box": "region_loss_weight", "target": "region_loss_weight",
                     "cand": "candidate_loss_weight", "rank": "relation_loss_weight", "near": "relation_loss_weight"}


def loss_hparams(config: ml_collections.ConfigDict) -> dict[str, np.ndarray]:
    """The loss's weights as float32 arrays, for the jitted step's `hp` beside `optim.hparams`:
    `loss_<term>` per region-head term of `LOSS_TERM_WEIGHTS` (scalars). As step inputs rather than
    constants, a sweep over them shares compiled programs (the persistent cache) as a sweep over the
    rates does. Raises ValueError for a weight that
    is negative or not finite."""
    out: dict[str, np.ndarray] = {}
    for term, key in LOSS_TERM_WEIGHTS.items():
        w = float(config.train.get(key, 1.0))
        if not (np.isfinite(w) and w >= 0):
            raise ValueError(f"train.{key} must be finite and >= 0, got {w}")
        out[f"loss_{term}"] = np.float32(w)
    return out
