"""Autoregressive decoding: greedy, sampling and beam search over a `tokens_to_logits` callback.

Every decoder here is a pure function with ONE `lax.while_loop` (T5X / Flax-WMT style), so it jits
with `max_len`, `beam_size` and the callbacks static, and decodes a whole batch of queries together.

The callback contract:

    tokens_to_logits(ids: int32[N, 1], cache, step: int32[]) -> (logits float[N, V], new_cache)

- `step` is the output position being predicted (0 for the first token after BOS); `ids` are the
  decoder inputs at that position (BOS at step 0, then the previous output token; rows that already
  ended are fed PAD and their logits ignored).
- `cache` is any pytree (e.g. the model's flax 'cache' collection). Leaves with ndim >= 1 must have
  the batch as leading axis; scalar leaves (e.g. a shared `cache_index`) are carried untouched.
  `beam_search` flattens beams into the batch (N = batch * beam, batch-major: row b * beam + k) by
  repeating every batched leaf, and re-gathers the rows by parent beam after each step. Anything the
  callback closes over instead (e.g. encoder outputs) must be tiled by the caller with
  `expand_to_beams`.

Output tokens exclude BOS, end with EOS (unless cut at `max_len`) and are PAD after it. PAD and BOS
are never generated.

Constraints are additive logit masks, `mask_fn(step, tokens [N, max_len], vocab_size) -> float[N|1, V]`
(0 = allowed, `NEG_INF` = forbidden), where `tokens` are the outputs so far (PAD from `step` on).
They compose by addition (`compose_constraints`) and can differ per query (`select_constraint`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import flax
import jax
import jax.numpy as jnp
from jax import lax

from sinvig_jax.constants import BIN_OFFSET, BOS_ID, BOX_LEN, EOS_ID, NUM_BINS, PAD_ID

# Finite, so a fully masked row never turns into NaNs; logits are clamped to it after masking.
NEG_INF = -1.0e9
_MIN_TEMPERATURE = 1e-6

Cache = Any
TokensToLogits = Callable[[jax.Array, Cache, jax.Array], tuple[jax.Array, Cache]]
LogitMaskFn = Callable[[jax.Array, jax.Array, int], jax.Array]


@flax.struct.dataclass
class DecodeOutput:
    """Result of `greedy` / `sample` (one sequence per query)."""

    tokens: jax.Array  # int32 [B, max_len], EOS-terminated, PAD after
    lengths: jax.Array  # int32 [B], number of tokens including EOS
    logprobs: jax.Array  # float32 [B], sum of token_logprobs
    token_logprobs: jax.Array  # float32 [B, max_len], log p(token) under the masked model, 0 after EOS


# ---------------------------------------------------------------------------------------------------
# Cache helpers.


def expand_to_beams(x: jax.Array, beam_size: int) -> jax.Array:
    """[B, ...] -> [B * beam_size, ...], each row repeated (the layout `beam_search` uses)."""
    return jnp.repeat(x, beam_size, axis=0)


def _map_batched(fn: Callable[[jax.Array], jax.Array], cache: Cache,
                 skip: Callable[[str], bool] | None = None) -> Cache:
    """`fn` on every batched leaf; scalar leaves, and leaves whose key path `skip` names, as they are."""
    return jax.tree_util.tree_map_with_path(
        lambda path, x: fn(x) if jnp.ndim(x) and not (skip and skip(jax.tree_util.keystr(path))) else x, cache)


def _check_cache(cache: Cache, batch_size: int) -> None:
    for path, leaf in jax.tree_util.tree_leaves_with_path(cache):
        if jnp.ndim(leaf) and jnp.shape(leaf)[0] != batch_size:
            raise ValueError(
                f"cache leaf {jax.tree_util.keystr(path)} has shape {jnp.shape(leaf)}: batched leaves need "
                f"the batch ({batch_size}) as leading axis (scalars are carried as they are)"
            )


def _step_logits(
    tokens_to_logits: TokensToLogits,
    ids: jax.Array,
    cache: Cache,
    step: jax.Array,
    tokens: jax.Array,
    bos_id: int,
    logit_mask_fn: LogitMaskFn | None,
) -> tuple[jax.Array, Cache]:
    """One callback call plus masking: float32 logits [N, V] with PAD/BOS and masked ids at NEG_INF."""
    logits, cache = tokens_to_logits(ids[:, None], cache, step)
    logits = logits.astype(jnp.float32)
    vocab_size = logits.shape[-1]
    never = jnp.zeros((vocab_size,), jnp.float32).at[PAD_ID].set(NEG_INF).at[bos_id].set(NEG_INF)
    logits = logits + never
    if logit_mask_fn is not None:
        logits = logits + logit_mask_fn(step, tokens, vocab_size)
    return jnp.maximum(logits, NEG_INF), cache


# ---------------------------------------------------------------------------------------------------
# Greedy and sampling: one sequence per query.


@flax.struct.dataclass
class _SingleState:
    step: jax.Array  # int32 [], position being predicted
    inputs: jax.Array  # int32 [B], decoder input at `step`
    tokens: jax.Array  # int32 [B, max_len]
    token_logprobs: jax.Array  # float32 [B, max_len]
    finished: jax.Array  # bool [B]
    cache: Cache


def _decode_single(
    choose: Callable[[jax.Array, jax.Array], jax.Array],
    tokens_to_logits: TokensToLogits,
    cache: Cache,
    batch_size: int,
    max_len: int,
    bos_id: int,
    eos_id: int,
    logit_mask_fn: LogitMaskFn | None,
) -> DecodeOutput:
    """Shared loop of greedy and sampling; `choose(logits, step) -> ids [B]` picks the next tokens."""
    _check_cache(cache, batch_size)
    init = _SingleState(
        step=jnp.array(0, jnp.int32),
        inputs=jnp.full((batch_size,), bos_id, jnp.int32),
        tokens=jnp.zeros((batch_size, max_len), jnp.int32),
        token_logprobs=jnp.zeros((batch_size, max_len), jnp.float32),
        finished=jnp.zeros((batch_size,), bool),
        cache=cache,
    )

    def cond(s: _SingleState) -> jax.Array:
        return (s.step < max_len) & ~jnp.all(s.finished)

    def body(s: _SingleState) -> _SingleState:
        logits, cache = _step_logits(tokens_to_logits, s.inputs, s.cache, s.step, s.tokens, bos_id, logit_mask_fn)
        next_ids = jnp.where(s.finished, PAD_ID, choose(logits, s.step).astype(jnp.int32))
        logp = jnp.take_along_axis(jax.nn.log_softmax(logits), next_ids[:, None], axis=-1)[:, 0]
        logp = jnp.where(s.finished, 0.0, logp)
        return _SingleState(
            step=s.step + 1,
            inputs=next_ids,
            tokens=s.tokens.at[:, s.step].set(next_ids),
            token_logprobs=s.token_logprobs.at[:, s.step].set(logp),
            finished=s.finished | (next_ids == eos_id),
            cache=cache,
        )

    final = lax.while_loop(cond, body, init)
    return DecodeOutput(
        tokens=final.tokens,
        lengths=jnp.sum(final.tokens != PAD_ID, axis=1).astype(jnp.int32),  # PAD is never generated
        logprobs=jnp.sum(final.token_logprobs, axis=1),
        token_logprobs=final.token_logprobs,
    )


def greedy(
    tokens_to_logits: TokensToLogits,
    cache: Cache,
    *,
    batch_size: int,
    max_len: int,
    bos_id: int = BOS_ID,
    eos_id: int = EOS_ID,
    logit_mask_fn: LogitMaskFn | None = None,
) -> DecodeOutput:
    """Greedy decoding: the arg-max token at every step, until every query emitted EOS or `max_len`."""
    return _decode_single(
        lambda logits, step: jnp.argmax(logits, axis=-1),
        tokens_to_logits,
        cache,
        batch_size,
        max_len,
        bos_id,
        eos_id,
        logit_mask_fn,
    )


def _top_p_filter(logits: jax.Array, top_p: jax.Array) -> jax.Array:
    """Nucleus filter: keeps the smallest set of top tokens whose probability reaches `top_p` (>= 1)."""
    sorted_logits = jnp.flip(jnp.sort(logits, axis=-1), axis=-1)
    probs = jax.nn.softmax(sorted_logits, axis=-1)
    mass_before = jnp.cumsum(probs, axis=-1) - probs
    keep = (mass_before < top_p).at[:, 0].set(True)
    threshold = jnp.min(jnp.where(keep, sorted_logits, jnp.inf), axis=-1, keepdims=True)
    return jnp.where(logits >= threshold, logits, -jnp.inf)


def sample(
    tokens_to_logits: TokensToLogits,
    cache: Cache,
    *,
    batch_size: int,
    max_len: int,
    rng: jax.Array,
    temperature: float | jax.Array = 1.0,
    top_p: float | jax.Array = 1.0,
    bos_id: int = BOS_ID,
    eos_id: int = EOS_ID,
    logit_mask_fn: LogitMaskFn | None = None,
) -> DecodeOutput:
    """Ancestral sampling from softmax(logits / temperature), restricted to the top-p nucleus.

    `temperature <= 0` is greedy. Step t uses `fold_in(rng, t)`, so a fixed `rng` reproduces the
    samples. `token_logprobs` are under the masked model distribution at temperature 1 (as T5X).
    `temperature` and `top_p` may be traced values.
    """
    temperature = jnp.asarray(temperature, jnp.float32)
    top_p = jnp.asarray(top_p, jnp.float32)

    def choose(logits: jax.Array, step: jax.Array) -> jax.Array:
        scaled = _top_p_filter(logits / jnp.maximum(temperature, _MIN_TEMPERATURE), top_p)
        sampled = jax.random.categorical(jax.random.fold_in(rng, step), scaled, axis=-1)
        return jnp.where(temperature > 0, sampled, jnp.argmax(logits, axis=-1))

    return _decode_single(choose, tokens_to_logits, cache, batch_size, max_len, bos_id, eos_id, logit_mask_fn)


# ---------------------------------------------------------------------------------------------------
# Beam search.


def length_penalty_factor(alpha: float | jax.Array, length: jax.Array | int) -> jax.Array:
    """GNMT / T5X brevity penalty ((5 + length) / 6) ** alpha; length counts EOS, not BOS."""
    return ((5.0 + jnp.asarray(length, jnp.float32)) / 6.0) ** alpha


@flax.struct.dataclass
class _BeamState:
    step: jax.Array  # int32 [], position being predicted
    live_seqs: jax.Array  # int32 [B, K, max_len], no EOS yet
    live_logprobs: jax.Array  # float32 [B, K], best first
    finished_seqs: jax.Array  # int32 [B, K, max_len], EOS-terminated
    finished_scores: jax.Array  # float32 [B, K], length-normalised, best first, NEG_INF when empty
    finished_flags: jax.Array  # bool [B, K], slot holds a real finished sequence
    cache: Cache  # batched leaves [B * K, ...]


def beam_search(
    tokens_to_logits: TokensToLogits,
    cache: Cache,
    *,
    batch_size: int,
    beam_size: int,
    max_len: int,
    bos_id: int = BOS_ID,
    eos_id: int = EOS_ID,
    length_penalty: float | jax.Array = 0.6,
    logit_mask_fn: LogitMaskFn | None = None,
    beam_invariant: Callable[[str], bool] | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Beam search with T5X bookkeeping: K live beams (no EOS yet) and the K best finished ones.

    `cache` has batched leaves [batch_size, ...]; they are tiled to [batch_size * beam_size, ...]
    here. Each step scores all K * V continuations of the live beams: the K best non-EOS ones become
    the new live beams (the cache rows are gathered from their parents), and the EOS continuation of
    every live beam competes, scored logprob / ((5 + len) / 6) ** length_penalty, with the finished
    ones. The loop stops at `max_len` or once no live beam can still beat the worst finished one of
    any query. A query short of K finished sequences at `max_len` fills the rest with its live
    beams (cut at `max_len`, same normalisation). Slots that never held a valid sequence (only when
    constraints allow fewer than K) score about NEG_INF.

    `beam_invariant(keystr_of_leaf_path) -> bool` marks cache leaves that the callback never writes
    per beam (e.g. the cross-attention K/V and the encoder mask): they are tiled once and not
    re-gathered each step. A parent beam is always one of its own query's K rows, and those rows of
    such a leaf are equal, so skipping the gather changes nothing but the memory traffic.

    Returns (tokens int32 [batch, beam, max_len], scores float32 [batch, beam]), best first.
    """
    B, K, L = batch_size, beam_size, max_len
    _check_cache(cache, B)
    alpha = jnp.asarray(length_penalty, jnp.float32)
    init = _BeamState(
        step=jnp.array(0, jnp.int32),
        live_seqs=jnp.zeros((B, K, L), jnp.int32),
        # All beams start identical: only the first one may expand at step 0.
        live_logprobs=jnp.tile(jnp.array([0.0] + [NEG_INF] * (K - 1), jnp.float32), (B, 1)),
        finished_seqs=jnp.zeros((B, K, L), jnp.int32),
        finished_scores=jnp.full((B, K), NEG_INF, jnp.float32),
        finished_flags=jnp.zeros((B, K), bool),
        cache=_map_batched(lambda x: expand_to_beams(x, K), cache),
    )

    def cond(s: _BeamState) -> jax.Array:
        # Log-probs only fall as beams grow, so a live beam's best reachable score is its log-prob
        # under the largest penalty still reachable (the penalty is monotonic in the length).
        best_penalty = jnp.maximum(length_penalty_factor(alpha, s.step + 1), length_penalty_factor(alpha, L))
        best_live = s.live_logprobs[:, 0] / best_penalty
        worst_finished = jnp.where(jnp.all(s.finished_flags, axis=1), jnp.min(s.finished_scores, axis=1), NEG_INF)
        return (s.step < L) & ~jnp.all(worst_finished > best_live)

    def body(s: _BeamState) -> _BeamState:
        flat_seqs = s.live_seqs.reshape(B * K, L)
        prev = lax.dynamic_index_in_dim(flat_seqs, jnp.maximum(s.step - 1, 0), axis=1, keepdims=False)
        ids = jnp.where(s.step == 0, bos_id, prev).astype(jnp.int32)
        logits, cache = _step_logits(tokens_to_logits, ids, s.cache, s.step, flat_seqs, bos_id, logit_mask_fn)
        V = logits.shape[-1]
        cand = s.live_logprobs[..., None] + jax.nn.log_softmax(logits).reshape(B, K, V)

        # Live: the K best continuations that did not end.
        live_logprobs, flat_idx = lax.top_k(cand.at[:, :, eos_id].set(-jnp.inf).reshape(B, K * V), K)
        parent, token = flat_idx // V, (flat_idx % V).astype(jnp.int32)
        live_seqs = jnp.take_along_axis(s.live_seqs, parent[..., None], axis=1).at[:, :, s.step].set(token)
        rows = (jnp.arange(B)[:, None] * K + parent).reshape(-1)
        cache = _map_batched(lambda x: jnp.take(x, rows, axis=0), cache, skip=beam_invariant)

        # Finished: every live beam's EOS continuation competes with the finished ones.
        # A log-prob this low holds a NEG_INF term (masked token or dead beam): not a real sequence.
        eos_ok = cand[:, :, eos_id] > 0.5 * NEG_INF
        eos_scores = jnp.where(eos_ok, cand[:, :, eos_id] / length_penalty_factor(alpha, s.step + 1), NEG_INF)
        eos_seqs = s.live_seqs.at[:, :, s.step].set(eos_id)
        scores = jnp.concatenate([s.finished_scores, eos_scores], axis=1)
        flags = jnp.concatenate([s.finished_flags, eos_ok], axis=1)
        seqs = jnp.concatenate([s.finished_seqs, eos_seqs], axis=1)
        finished_scores, keep = lax.top_k(jnp.where(flags, scores, -jnp.inf), K)
        return _BeamState(
            step=s.step + 1,
            live_seqs=live_seqs,
            live_logprobs=live_logprobs,
            finished_seqs=jnp.take_along_axis(seqs, keep[..., None], axis=1),
            finished_scores=jnp.where(jnp.take_along_axis(flags, keep, axis=1), finished_scores, NEG_INF),
            finished_flags=jnp.take_along_axis(flags, keep, axis=1),
            cache=cache,
        )

    final = lax.while_loop(cond, body, init)
    # Finished sequences first (already best first), then live ones cut at max_len.
    num_finished = jnp.sum(final.finished_flags, axis=1, keepdims=True)  # [B, 1]
    slot = jnp.arange(K)[None, :]
    pick = jnp.where(slot < num_finished, slot, K + slot - num_finished)  # [B, K] into concat below
    seqs = jnp.concatenate([final.finished_seqs, final.live_seqs], axis=1)
    scores = jnp.concatenate([final.finished_scores, final.live_logprobs / length_penalty_factor(alpha, L)], axis=1)
    return jnp.take_along_axis(seqs, pick[..., None], axis=1), jnp.take_along_axis(scores, pick, axis=1)


# ---------------------------------------------------------------------------------------------------
# Constraints (additive logit masks).


def _bin_ids(vocab_size: int, bin_offset: int, num_bins: int) -> jax.Array:
    ids = jnp.arange(vocab_size)
    return (ids >= bin_offset) & (ids < bin_offset + num_bins)


def box_constraint(*, bin_offset: int = BIN_OFFSET, num_bins: int = NUM_BINS, eos_id: int = EOS_ID) -> LogitMaskFn:
    """Exactly four location tokens, then EOS: steps 0-3 allow only bins, later steps only EOS."""

    def mask_fn(step: jax.Array, tokens: jax.Array, vocab_size: int) -> jax.Array:
        allowed = jnp.where(
            step < BOX_LEN, _bin_ids(vocab_size, bin_offset, num_bins), jnp.arange(vocab_size) == eos_id
        )
        return jnp.where(allowed, 0.0, NEG_INF)[None, :]

    return mask_fn


def text_constraint(*, bin_offset: int = BIN_OFFSET, num_bins: int = NUM_BINS) -> LogitMaskFn:
    """Text only: location tokens are never allowed."""

    def mask_fn(step: jax.Array, tokens: jax.Array, vocab_size: int) -> jax.Array:
        return jnp.where(_bin_ids(vocab_size, bin_offset, num_bins), NEG_INF, 0.0)[None, :]

    return mask_fn


def no_repeat_ngram(n: int) -> LogitMaskFn:
    """Forbids any token that would repeat an n-gram already in the output (BOS not counted)."""
    if n < 1:
        raise ValueError(f"no_repeat_ngram needs n >= 1, got {n}")

    def mask_fn(step: jax.Array, tokens: jax.Array, vocab_size: int) -> jax.Array:
        N, L = tokens.shape
        if L < n:
            return jnp.zeros((1, vocab_size), jnp.float32)
        starts = jnp.arange(L - n + 1)
        windows = tokens[:, starts[:, None] + jnp.arange(n)[None, :]]  # [N, S, n]
        suffix = jnp.take(tokens, jnp.clip(step - (n - 1) + jnp.arange(n - 1), 0, L - 1), axis=1)  # [N, n-1]
        # Window s bans its last token if it ends before `step` and its head equals the current suffix.
        match = jnp.all(windows[:, :, :-1] == suffix[:, None, :], axis=-1) & (starts + n - 1 < step)[None, :]
        penalty = jnp.where(match, NEG_INF, 0.0)
        return jnp.zeros((N, vocab_size), jnp.float32).at[jnp.arange(N)[:, None], windows[:, :, -1]].min(penalty)

    return mask_fn


def compose_constraints(*mask_fns: LogitMaskFn | None) -> LogitMaskFn:
    """The sum of several masks (a token is allowed iff every mask allows it); `None`s are skipped."""
    fns = [fn for fn in mask_fns if fn is not None]

    def mask_fn(step: jax.Array, tokens: jax.Array, vocab_size: int) -> jax.Array:
        total = jnp.zeros((1, vocab_size), jnp.float32)
        for fn in fns:
            total = total + fn(step, tokens, vocab_size)
        return total

    return mask_fn


def select_constraint(use_first: jax.Array, if_true: LogitMaskFn, if_false: LogitMaskFn) -> LogitMaskFn:
    """Per-query choice between two masks: `use_first` is bool [batch] (e.g. box vs. text roles).

    Works for beam search too: rows are laid out batch-major, so each flag is repeated over beams.
    """

    def mask_fn(step: jax.Array, tokens: jax.Array, vocab_size: int) -> jax.Array:
        rows, batch = tokens.shape[0], use_first.shape[0]
        if rows % batch:
            raise ValueError(f"{rows} decoding rows are not a multiple of the {batch} flags")
        cond = jnp.repeat(use_first, rows // batch)[:, None]
        return jnp.where(cond, if_true(step, tokens, vocab_size), if_false(step, tokens, vocab_size))

    return mask_fn


# ---------------------------------------------------------------------------------------------------
# Stop decision.


def yes_no_decision(
    logits: jax.Array, yes_id: int, no_id: int, threshold: float | jax.Array = 0.5
) -> tuple[jax.Array, jax.Array]:
    """The stop predictor: p_yes = softmax over just {yes, no} of the first-step logits [B, V].

    Returns (is_yes bool [B] = p_yes >= threshold, p_yes float32 [B]).
    """
    logits = logits.astype(jnp.float32)
    p_yes = jax.nn.sigmoid(logits[:, yes_id] - logits[:, no_id])
    return p_yes >= threshold, p_yes
