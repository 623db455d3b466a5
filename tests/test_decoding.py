"""Decoding on hand-written logits (Markov tables), no model: greedy, sampling, beam search, masks."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sinvig_jax import decoding as dec

PAD, BOS, EOS = dec.PAD_ID, dec.BOS_ID, dec.EOS_ID
V = 7  # PAD, BOS, EOS and four "text" tokens
A, B, C, D = 3, 4, 5, 6

_DECODER_STATICS = ("tokens_to_logits", "batch_size", "beam_size", "max_len", "bos_id", "eos_id", "logit_mask_fn",
                    "beam_invariant")
greedy = jax.jit(dec.greedy, static_argnames=[n for n in _DECODER_STATICS if n not in ("beam_size", "beam_invariant")])
sample = jax.jit(dec.sample, static_argnames=[n for n in _DECODER_STATICS if n not in ("beam_size", "beam_invariant")])
beam_search = jax.jit(dec.beam_search, static_argnames=_DECODER_STATICS)


# ---------------------------------------------------------------------------------------------------
# A second-order Markov "model" whose state lives in the cache.


def markov2(ids, cache, step):
    """Next-token logits = table[query][prev, cur]. `prev` (the input one step back) is cache state,
    so a beam search that gathers cache rows wrongly reads the wrong history; the scalar `index`
    must equal `step` (NaN logits otherwise)."""
    cur = ids[:, 0]
    rows = jnp.arange(cur.shape[0])
    logits = cache["table"][rows, cache["prev"], cur]
    logits = jnp.where(cache["index"] == step, logits, jnp.nan)
    return logits, {"table": cache["table"], "prev": cur, "index": cache["index"] + 1}


def markov_cache(tables):
    tables = jnp.asarray(tables, jnp.float32)
    return {"table": tables, "prev": jnp.zeros(tables.shape[0], jnp.int32), "index": jnp.array(0, jnp.int32)}


def first_order(*rows_by_query):
    """Tables [Q, V, V, V] from first-order probability rows {token: {next: p}} (unlisted p = 1e-4)."""
    tables = np.full((len(rows_by_query), V, V, V), np.log(1e-4), np.float32)
    for q, rows in enumerate(rows_by_query):
        for cur, nxt in rows.items():
            for tok, p in nxt.items():
                tables[q, :, cur, tok] = np.log(p)
    return tables


def random_tables(seed, num_queries, scale=2.0):
    return (scale * np.random.default_rng(seed).normal(size=(num_queries, V, V, V))).astype(np.float32)


def dominant_tables(seed, num_queries):
    """Random tables with one clearly best next token (p > .9) per history: a larger text id or EOS,
    so the greedy path climbs and ends with EOS within five tokens."""
    rng = np.random.default_rng(seed)
    tables = random_tables(seed, num_queries, scale=0.5)
    for q, prev, cur in np.ndindex(num_queries, V, V):
        choices = [EOS] * (cur != BOS) + list(range(max(cur + 1, A), V))
        tables[q, prev, cur, rng.choice(choices) if choices else EOS] = 6.0
    return tables


def _log_softmax(x):
    x = np.array(x, np.float64)
    x[..., [PAD, BOS]] = -np.inf  # never generated
    return x - np.logaddexp.reduce(x, axis=-1, keepdims=True)


def penalty(alpha, length):
    return ((5.0 + length) / 6.0) ** alpha


def reference_finished(table, max_len, alpha):
    """Every EOS-terminated sequence of one query, (tokens padded to max_len, score), best first."""
    out = []

    def expand(prev, cur, seq, logp):
        lp = _log_softmax(table[prev, cur])
        for tok in range(EOS, V):
            if tok == EOS:
                full = seq + [EOS]
                out.append((full + [PAD] * (max_len - len(full)), (logp + lp[EOS]) / penalty(alpha, len(full))))
            elif len(seq) + 1 < max_len:
                expand(cur, tok, seq + [tok], logp + lp[tok])

    expand(PAD, BOS, [], 0.0)
    return sorted(out, key=lambda x: -x[1])


def reference_greedy(table, max_len):
    prev, cur, seq, logp = PAD, BOS, [], 0.0
    while len(seq) < max_len and (not seq or seq[-1] != EOS):
        lp = _log_softmax(table[prev, cur])
        tok = int(np.argmax(lp))
        seq, logp, prev, cur = seq + [tok], logp + lp[tok], cur, tok
    return seq + [PAD] * (max_len - len(seq)), logp


# The classic trap: A is locally best but every continuation of it is poor; B then EOS is best.
TRAP = {
    BOS: {A: 0.55, B: 0.45},
    A: {C: 0.3, D: 0.25, B: 0.2, EOS: 0.25},
    B: {EOS: 0.99},
    C: {EOS: 0.99},
    D: {EOS: 0.99},
}
# Short "A EOS" (p .5) vs long "B C D EOS" (p .45): the length penalty decides.
SHORT_LONG = {BOS: {A: 0.5, B: 0.45}, A: {EOS: 1.0}, B: {C: 1.0}, C: {D: 1.0}, D: {EOS: 1.0}}


def counting(fn, counter):
    """Wraps a callback so that every executed decoding step appends to `counter` (under jit too)."""

    def wrapped(ids, cache, step):
        jax.debug.callback(lambda s: counter.append(int(s)), step)
        return fn(ids, cache, step)

    return wrapped


# ---------------------------------------------------------------------------------------------------
# Greedy and beam search.


def test_beam_escapes_greedy_trap():
    tables = first_order(TRAP)
    steps = []
    out = greedy(counting(markov2, steps), markov_cache(tables), batch_size=1, max_len=6)
    np.testing.assert_array_equal(out.tokens[0, :4], [A, C, EOS, PAD])
    assert steps == [0, 1, 2]  # stops as soon as every query ended

    steps = []
    tokens, scores = beam_search(
        counting(markov2, steps), markov_cache(tables), batch_size=1, beam_size=2, max_len=6, length_penalty=0.0
    )
    best_tokens, best_score = reference_finished(tables[0], 6, 0.0)[0]
    np.testing.assert_array_equal(tokens[0, 0], best_tokens)
    np.testing.assert_array_equal(tokens[0, 0, :3], [B, EOS, PAD])
    np.testing.assert_allclose(scores[0, 0], best_score, atol=1e-4)
    assert scores[0, 0] > out.logprobs[0] + 0.5
    assert len(steps) == 3  # early stop: after step 2 no live beam can beat the finished ones


def test_wide_beam_is_exhaustive_and_keeps_cache_consistent():
    # 4 non-EOS tokens and max_len 3: 16 beams hold every live prefix, so the K best finished
    # sequences must be exactly the K best of all 21 EOS-terminated ones. The callback's state
    # (previous token, step index) lives in the cache, so this also checks tiling and gathering.
    max_len, K, alpha = 3, 16, 0.6
    tables = random_tables(0, num_queries=2)
    tokens, scores = beam_search(
        markov2, markov_cache(tables), batch_size=2, beam_size=K, max_len=max_len, length_penalty=alpha
    )
    assert tokens.shape == (2, K, max_len) and scores.shape == (2, K)
    for q in range(2):
        ref = reference_finished(tables[q], max_len, alpha)[:K]
        np.testing.assert_array_equal(tokens[q], [t for t, _ in ref])
        np.testing.assert_allclose(scores[q], [s for _, s in ref], rtol=1e-5, atol=1e-5)


def test_length_penalty_changes_the_choice_and_finished_beams_are_kept():
    tables = first_order(SHORT_LONG)
    short, long_ = [A, EOS, PAD, PAD, PAD, PAD], [B, C, D, EOS, PAD, PAD]
    for alpha, expected in [(0.0, [short, long_]), (1.0, [long_, short])]:
        tokens, scores = beam_search(
            markov2, markov_cache(tables), batch_size=1, beam_size=2, max_len=6, length_penalty=alpha
        )
        # Both the early-finished short sequence and the long one are returned, PAD after EOS.
        np.testing.assert_array_equal(tokens[0], expected)
        ref = dict((tuple(t), s) for t, s in reference_finished(tables[0], 6, alpha))
        np.testing.assert_allclose(scores[0], [ref[tuple(t)] for t in expected], atol=1e-4)
        assert scores[0, 0] > scores[0, 1]


def test_beam_size_one_equals_greedy():
    # When greedy ends with EOS and each step's best token has p > .9, no EOS taken earlier can beat
    # it, so a 1-beam search follows greedy exactly.
    tables = dominant_tables(1, num_queries=3)
    out = greedy(markov2, markov_cache(tables), batch_size=3, max_len=6)
    tokens, scores = beam_search(
        markov2, markov_cache(tables), batch_size=3, beam_size=1, max_len=6, length_penalty=0.0
    )
    np.testing.assert_array_equal(tokens[:, 0], out.tokens)
    np.testing.assert_allclose(scores[:, 0], out.logprobs, atol=1e-5)
    for q in range(3):
        ref_tokens, ref_logp = reference_greedy(tables[q], 6)
        np.testing.assert_array_equal(out.tokens[q], ref_tokens)
        np.testing.assert_allclose(out.logprobs[q], ref_logp, atol=1e-4)


def test_greedy_eos_padding_lengths_and_logprobs():
    tables = first_order({BOS: {A: 0.9}, A: {EOS: 0.9}}, SHORT_LONG | {BOS: {B: 0.9}})
    out = greedy(markov2, markov_cache(tables), batch_size=2, max_len=6)
    np.testing.assert_array_equal(out.tokens, [[A, EOS, 0, 0, 0, 0], [B, C, D, EOS, 0, 0]])
    np.testing.assert_array_equal(out.lengths, [2, 4])
    np.testing.assert_array_equal(out.token_logprobs[:, 4:], 0.0)
    for q in range(2):
        np.testing.assert_allclose(out.logprobs[q], reference_greedy(tables[q], 6)[1], atol=1e-4)
    np.testing.assert_allclose(out.logprobs, out.token_logprobs.sum(1), atol=1e-6)


def test_batched_decoding_equals_one_query_at_a_time():
    tables = random_tables(2, num_queries=3)
    batched = greedy(markov2, markov_cache(tables), batch_size=3, max_len=5)
    b_tokens, b_scores = beam_search(markov2, markov_cache(tables), batch_size=3, beam_size=3, max_len=5)
    for q in range(3):
        single = greedy(markov2, markov_cache(tables[q : q + 1]), batch_size=1, max_len=5)
        np.testing.assert_array_equal(batched.tokens[q], single.tokens[0])
        np.testing.assert_allclose(batched.logprobs[q], single.logprobs[0], atol=1e-5)
        s_tokens, s_scores = beam_search(markov2, markov_cache(tables[q : q + 1]), batch_size=1, beam_size=3, max_len=5)
        np.testing.assert_array_equal(b_tokens[q], s_tokens[0])
        np.testing.assert_allclose(b_scores[q], s_scores[0], atol=1e-5)


def test_jit_compiles_once_per_shape():
    traces = []

    def model(ids, cache, step):
        traces.append(ids.shape)  # Python side effect: runs only while tracing
        return markov2(ids, cache, step)

    for seed in range(2):
        greedy(model, markov_cache(random_tables(seed, 2)), batch_size=2, max_len=4)
    assert traces == [(2, 1)]
    for seed in range(2):
        beam_search(model, markov_cache(random_tables(seed, 2)), batch_size=2, beam_size=3, max_len=4)
    assert traces == [(2, 1), (6, 1)]
    greedy(model, markov_cache(random_tables(0, 3)), batch_size=3, max_len=4)
    assert traces == [(2, 1), (6, 1), (3, 1)]


def test_cache_leaves_must_lead_with_the_batch():
    bad = markov_cache(random_tables(0, 2)) | {"oops": jnp.zeros((3, 5))}
    with pytest.raises(ValueError, match="oops"):
        dec.greedy(markov2, bad, batch_size=2, max_len=4)


# ---------------------------------------------------------------------------------------------------
# Sampling.


def test_sampling_limits_equal_greedy_and_fixed_rng_reproduces():
    tables = random_tables(3, num_queries=4)
    cache = markov_cache(tables)
    ref = greedy(markov2, cache, batch_size=4, max_len=6).tokens
    run = functools.partial(sample, markov2, cache, batch_size=4, max_len=6)
    rng = jax.random.key(0)
    for temperature, top_p in [(0.0, 1.0), (1e-5, 1.0), (1.0, 1e-6)]:
        np.testing.assert_array_equal(run(rng=rng, temperature=temperature, top_p=top_p).tokens, ref)
    first = run(rng=rng, temperature=1.0)
    np.testing.assert_array_equal(run(rng=rng, temperature=1.0).tokens, first.tokens)
    assert not np.array_equal(run(rng=jax.random.key(1), temperature=1.0).tokens, first.tokens)
    # Log-probs are those of the sampled tokens under the (untempered) model.
    for q in range(4):
        seq = [t for t in np.asarray(first.tokens[q]) if t != PAD]
        hist = [PAD, BOS] + seq
        expect = sum(_log_softmax(tables[q, hist[i], hist[i + 1]])[hist[i + 2]] for i in range(len(seq)))
        np.testing.assert_allclose(first.logprobs[q], expect, atol=1e-4)


def test_sampling_distribution_temperature_and_nucleus():
    n = 4000
    probs = np.array([0.5, 0.3, 0.2])
    logits = np.full((V,), -30.0, np.float32)
    logits[[A, B, C]] = np.log(probs)

    def model(ids, cache, step):
        return jnp.broadcast_to(jnp.asarray(logits), (ids.shape[0], V)), cache

    sharpen = np.sqrt(probs) / np.sqrt(probs).sum()
    for temperature, top_p, expected in [(1.0, 1.0, probs), (1.0, 0.7, [0.625, 0.375, 0.0]), (2.0, 1.0, sharpen)]:
        out = sample(model, {}, batch_size=n, max_len=1, rng=jax.random.key(7), temperature=temperature, top_p=top_p)
        freq = [(out.tokens[:, 0] == t).mean() for t in (A, B, C)]
        np.testing.assert_allclose(freq, expected, atol=0.03)
        assert np.isin(out.tokens[:, 0], [A, B, C]).all()


# ---------------------------------------------------------------------------------------------------
# Constraints.

VOCAB = dec.BIN_OFFSET + dec.NUM_BINS + 6  # bins plus a few text ids


def _preferring(bins: bool):
    """First-order logits over the real vocabulary that strongly prefer text (or bins)."""

    def model(ids, cache, step):
        v = jnp.arange(VOCAB)[None, :]
        is_bin = (v >= dec.BIN_OFFSET) & (v < dec.BIN_OFFSET + dec.NUM_BINS)
        logits = jnp.sin(ids.astype(jnp.float32) * 0.37 + v * 1.3) + 10.0 * (is_bin == bins) + 3.0 * (v == EOS)
        return logits, cache

    return model


def _is_box(seq):
    seq = np.asarray(seq)
    bins = (seq[:4] >= dec.BIN_OFFSET) & (seq[:4] < dec.BIN_OFFSET + dec.NUM_BINS)
    return bool(bins.all() and seq[4] == EOS and (seq[5:] == PAD).all())


def _has_bins(seq):
    seq = np.asarray(seq)
    return bool(((seq >= dec.BIN_OFFSET) & (seq < dec.BIN_OFFSET + dec.NUM_BINS)).any())


def test_box_constraint_gives_four_bins_then_eos():
    model, box, cache = _preferring(bins=False), dec.box_constraint(), {"x": jnp.zeros((2, 3))}
    assert not _has_bins(greedy(model, cache, batch_size=2, max_len=8).tokens)  # the model wants text
    out = greedy(model, cache, batch_size=2, max_len=8, logit_mask_fn=box)
    drawn = sample(model, cache, batch_size=2, max_len=8, rng=jax.random.key(0), logit_mask_fn=box)
    tokens, scores = beam_search(model, cache, batch_size=2, beam_size=3, max_len=8, logit_mask_fn=box)
    for seq in [*out.tokens, *drawn.tokens, *tokens.reshape(-1, 8)]:
        assert _is_box(seq), seq
    np.testing.assert_array_equal(out.lengths, [5, 5])
    assert (scores > 0.5 * dec.NEG_INF).all()
    assert len({tuple(np.asarray(t)) for t in tokens[0]}) == 3  # three distinct boxes


def test_text_constraint_and_per_query_roles():
    model = _preferring(bins=True)  # the model wants bins
    out = greedy(model, {}, batch_size=2, max_len=6, logit_mask_fn=dec.text_constraint())
    assert not _has_bins(out.tokens)
    # One batch, two roles: query 0 must answer a box, query 1 text.
    roles = dec.select_constraint(jnp.array([True, False]), dec.box_constraint(), dec.text_constraint())
    tokens, _ = beam_search(model, {}, batch_size=2, beam_size=2, max_len=6, logit_mask_fn=roles)
    drawn = sample(model, {}, batch_size=2, max_len=6, rng=jax.random.key(1), logit_mask_fn=roles)
    for seq in [tokens[0, 0], tokens[0, 1], drawn.tokens[0]]:
        assert _is_box(seq), seq
    for seq in [tokens[1, 0], tokens[1, 1], drawn.tokens[1]]:
        assert not _has_bins(seq), seq


def _repeats_ngram(seq, n):
    seq = [int(t) for t in seq if t != PAD]
    grams = [tuple(seq[i : i + n]) for i in range(len(seq) - n + 1)]
    return len(grams) != len(set(grams))


def test_no_repeat_ngram_mask_and_composition():
    mask = jax.jit(dec.no_repeat_ngram(2), static_argnums=2)(3, jnp.array([[A, B, A, 0, 0], [A, B, C, 0, 0]]), V)
    np.testing.assert_array_equal(mask[0] < 0, np.arange(V) == B)  # "A B" already seen, last is A
    np.testing.assert_array_equal(mask[1], 0.0)

    loop = first_order({BOS: {A: 0.9}, A: {B: 0.8, C: 0.1}, B: {A: 0.8, D: 0.1}, C: {A: 0.5}, D: {B: 0.5}})
    cache = markov_cache(loop)
    assert _repeats_ngram(greedy(markov2, cache, batch_size=1, max_len=8).tokens[0], 2)
    for n in (2, 3):
        out = greedy(markov2, cache, batch_size=1, max_len=8, logit_mask_fn=dec.no_repeat_ngram(n))
        assert not _repeats_ngram(out.tokens[0], n), out.tokens
    # Composed with a text mask that treats C and D as "bins": only A, B and EOS remain.
    both = dec.compose_constraints(dec.no_repeat_ngram(2), None, dec.text_constraint(bin_offset=C, num_bins=2))
    tokens, scores = beam_search(markov2, cache, batch_size=1, beam_size=2, max_len=8, logit_mask_fn=both)
    for seq in tokens[0]:
        assert not _repeats_ngram(seq, 2) and not np.isin(seq, [C, D]).any(), seq


# ---------------------------------------------------------------------------------------------------
# Stop decision.


def test_yes_no_decision():
    yes, no = 5, 6
    logits = np.zeros((3, V), np.float32)
    logits[0, [yes, no]] = [2.0, 0.0]
    logits[2, [yes, no]] = [0.0, 1.0]
    logits[:, A] = 50.0  # other tokens do not matter
    is_yes, p_yes = dec.yes_no_decision(jnp.asarray(logits), yes, no, threshold=0.5)
    np.testing.assert_allclose(p_yes, [1 / (1 + np.exp(-2.0)), 0.5, 1 / (1 + np.exp(1.0))], rtol=1e-6)
    np.testing.assert_array_equal(is_yes, [True, True, False])
    np.testing.assert_array_equal(
        dec.yes_no_decision(jnp.asarray(logits), yes, no, threshold=0.6)[0], [True, False, False]
    )


def test_reference_enumeration_is_complete():
    # Sanity of the test oracle itself: all EOS-terminated sequences of length <= 3 over 4 tokens.
    seqs = reference_finished(random_tables(0, 1)[0], 3, 0.0)
    assert len(seqs) == sum(4**k for k in range(3))
    assert len({tuple(s) for s, _ in seqs}) == len(seqs)


def test_beam_invariant_leaves_are_not_regathered():
    # The per-query table is the same in every beam of a query: skipping its gather changes nothing.
    # Marking the per-beam history `prev` invariant is wrong, and must show (the predicate is used).
    tables = random_tables(3, num_queries=2)
    search = functools.partial(beam_search, markov2, markov_cache(tables), batch_size=2, beam_size=4, max_len=5)
    want_tokens, want_scores = search()
    tokens, scores = search(beam_invariant=lambda path: path == "['table']")
    np.testing.assert_array_equal(tokens, want_tokens)
    np.testing.assert_allclose(scores, want_scores, rtol=1e-6)
    wrong_tokens, _ = search(beam_invariant=lambda path: path == "['prev']")
    assert not np.array_equal(wrong_tokens, want_tokens)


def test_encoder_side_cache_names_the_cross_attention_and_mask_leaves():
    from sinvig_jax.inference import encoder_side_cache
    from sinvig_jax.models import build_model, get_model_config
    from sinvig_jax.models.encdec import init_cache, init_variables

    cfg = get_model_config("tabletop_tiny")
    model = build_model(cfg)
    params = jax.eval_shape(lambda r: init_variables(model, r), jax.random.key(0))["params"]
    enc = jax.ShapeDtypeStruct((2, 9, cfg.d_model), jnp.float32)
    cache = jax.eval_shape(lambda p, e, m: init_cache(model, p, e, m, 6), params, enc,
                           jax.ShapeDtypeStruct((2, 9), bool))
    marked = {jax.tree_util.keystr(p): encoder_side_cache(jax.tree_util.keystr(p))
              for p, _ in jax.tree_util.tree_leaves_with_path(cache)}
    assert marked["['decoder']['enc_mask']"] and not marked["['decoder']['position']"]
    for layer in range(cfg.dec_layers):
        for kv in ("cached_key", "cached_value"):
            assert marked[f"['decoder']['layer_{layer}']['cross_attn']['{kv}']"]
            assert not marked[f"['decoder']['layer_{layer}']['self_attn']['{kv}']"]
