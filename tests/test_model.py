"""Model behaviour: shapes, causality, padding invariance, cached decoding, BatchNorm, remat/scan,
and the same properties with OFA's relative-position biases (config rel_pos_bias).

One tiny model is built and compiled once per module (fixtures); large variants only go through
jax.eval_shape (no weights allocated).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sinvig_jax import summary
from sinvig_jax.models import (
    VARIANTS,
    build_model,
    get_model_config,
    init_cache,
    init_variables,
    make_tokens_to_logits,
    param_partition_specs,
    stack_layer_params,
)
from sinvig_jax.models.layers import (
    NUM_TEXT_REL,
    TEXT_BUCKETS,
    drop_path_rates,
    encoder_rel_index,
    num_image_rel,
    text_rel_buckets,
)
from sinvig_jax.models.resnet import ResNet, resnet_out_channels, resnet_stride
from sinvig_jax.models.sizes import OFA_PARAMS_M

B, IMG, ENC_LEN, DEC_LEN, VOCAB = 2, 16, 10, 8, 64


def tiny_config(**overrides):
    c = get_model_config("tabletop_tiny")
    c.update(d_model=32, num_heads=4, enc_layers=2, dec_layers=2, ffn_dim=64, resnet_width=8,
             resnet_stages=1, image_size=IMG, max_enc_text_len=16, max_dec_len=DEC_LEN,
             vocab_size=VOCAB, dropout=0.1, drop_path=0.2)
    c.update(overrides)
    return c


@pytest.fixture(scope="module")
def batch():
    rng = np.random.RandomState(0)
    images = jnp.asarray(rng.uniform(-1, 1, (B, IMG, IMG, 3)), jnp.float32)
    enc = rng.randint(4, VOCAB, (B, ENC_LEN))
    enc[1, 6:] = 0  # second example has padding
    dec = rng.randint(4, VOCAB, (B, DEC_LEN))
    dec[:, 0] = 1  # BOS
    return images, jnp.asarray(enc, jnp.int32), jnp.asarray(dec, jnp.int32)


@pytest.fixture(scope="module")
def tiny(batch):
    model = build_model(tiny_config())
    variables = jax.jit(lambda r: init_variables(model, r))(jax.random.key(0, impl="rbg"))
    forward = jax.jit(lambda v, *xs: model.apply(v, *xs, train=False))
    logits = forward(variables, *batch)
    return model, variables, forward, logits


def max_diff(a, b) -> float:
    return float(jnp.max(jnp.abs(jnp.asarray(a) - jnp.asarray(b))))


def test_resnet_stride_and_channels():
    paper = jax.eval_shape(lambda x: ResNet(152, 64, 3).init_with_output(jax.random.key(0), x)[0],
                           jax.ShapeDtypeStruct((1, 512, 512, 3), jnp.float32))
    assert paper.shape == (1, 32, 32, 1024)  # stride 16, 1024 channels: 32x32 image tokens
    small = jax.eval_shape(lambda x: ResNet(18, 16, 3).init_with_output(jax.random.key(0), x)[0],
                           jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32))
    assert small.shape == (1, 4, 4, resnet_out_channels(18, 16, 3)) == (1, 4, 4, 64)
    # ResNet-10: the same grid and channels from one basic block per stage, half of ResNet-18's convs
    r10, r18 = (jax.eval_shape(ResNet(d, 16, 3).init, jax.random.key(0), jnp.zeros((1, 64, 64, 3))) for d in (10, 18))
    convs = lambda v: sum(k[-1].key == "kernel" for k, _ in jax.tree_util.tree_leaves_with_path(v))  # noqa: E731
    assert convs(r10) == 1 + 3 * 2 + 2 and convs(r18) == 1 + 3 * 4 + 2  # stem, 3x3s, 1x1 downsamples


@pytest.mark.parametrize("variant", VARIANTS)
def test_variant_shapes_and_param_counts(variant):
    c = get_model_config(variant)
    model = build_model(c)
    images = jax.ShapeDtypeStruct((2, c.image_size, c.image_size, 3), jnp.float32)
    enc = jax.ShapeDtypeStruct((2, 7), jnp.int32)
    dec = jax.ShapeDtypeStruct((2, 5), jnp.int32)
    logits, variables = jax.eval_shape(
        lambda r, *xs: model.init_with_output(r, *xs, train=False), jax.random.key(0), images,
        enc, dec)  # shapes only: no weights are allocated
    assert logits.shape == (2, 5, c.vocab_size) and logits.dtype == jnp.float32
    total = summary.count_params(variables["params"])["total"] / 1e6
    if variant == "huge":  # the paper's model: within 3% of OFA-huge's 930M
        assert abs(total / OFA_PARAMS_M["huge"] - 1) < 0.03, total
    elif variant in OFA_PARAMS_M:  # same family; smaller ones differ by position tables / vocab
        assert abs(total / OFA_PARAMS_M[variant] - 1) < 0.15, total
    else:
        assert total < 3, total  # tabletop_tiny stays CPU sized


def test_logits_shape_and_train_mode_is_stochastic(tiny, batch):
    model, variables, _, logits = tiny
    assert logits.shape == (B, DEC_LEN, VOCAB) and logits.dtype == jnp.float32
    train = jax.jit(lambda seed: model.apply(variables, *batch, train=True,
                                             rngs={"dropout": jax.random.key(seed)}))
    assert max_diff(train(1), train(2)) > 1e-3  # dropout / drop-path active in training
    np.testing.assert_allclose(drop_path_rates(0.2, 5), [0, 0.05, 0.1, 0.15, 0.2], atol=1e-9)


def test_decoder_is_causal(tiny, batch):
    _, variables, forward, logits = tiny
    images, enc, dec = batch
    t = 5
    changed = forward(variables, images, enc, dec.at[:, t].set((dec[:, t] + 1) % VOCAB))
    assert max_diff(changed[:, :t], logits[:, :t]) < 1e-6  # earlier positions unaffected
    assert max_diff(changed[:, t:], logits[:, t:]) > 1e-3  # the change is visible from t on


def test_padding_invariance(tiny, batch):
    _, variables, forward, logits = tiny
    images, enc, dec = batch
    padded = jnp.pad(enc, ((0, 0), (0, 5)))  # 5 extra pad tokens
    # Exact in exact arithmetic (pads are masked from every attention); float32 summation order
    # may differ with the length, hence 1e-5.
    assert max_diff(forward(variables, images, padded, dec), logits) < 1e-5
    # ...whereas non-pad tokens in those slots do change the output (the mask is what matters).
    filled = padded.at[:, ENC_LEN:].set(7)
    assert max_diff(forward(variables, images, filled, dec), logits) > 1e-3


def cached_decode(model, params, batch, cache_len):
    """Teacher-forced one-token-at-a-time decoding of batch's decoder inputs with the KV cache:
    (logits [B, cache_len, V], final cache)."""
    images, enc, dec = batch

    @jax.jit
    def prefill(params):
        enc_out, enc_mask = model.apply({"params": params}, images, enc, method=model.encode)
        return init_cache(model, params, enc_out, enc_mask, cache_len)

    cache = prefill(params)
    step_fn = jax.jit(make_tokens_to_logits(model, params))
    steps = []
    for i in range(cache_len):
        step_logits, cache = step_fn(dec[:, i : i + 1], cache, i)
        steps.append(step_logits)
    return jnp.stack(steps, axis=1), cache


@pytest.mark.parametrize("scan", [False, True])
def test_cached_decoding_matches_full_forward(tiny, batch, scan):
    model, variables, _, logits = tiny
    params = variables["params"]
    if scan:
        model, params = build_model(tiny_config(scan=True)), stack_layer_params(params)
    step_logits, cache = cached_decode(model, params, batch, DEC_LEN)
    for leaf in jax.tree.leaves(cache):  # batch first everywhere except the position scalar
        assert leaf.ndim == 0 or leaf.shape[0] == B
    diff = max_diff(step_logits, logits)
    assert diff < 1e-4, f"cached vs full decoding max abs diff {diff}"  # measured ~2e-6
    assert int(cache["decoder"]["position"]) == DEC_LEN


def test_remat_and_scan_match_plain(tiny, batch):
    model, variables, _, logits = tiny
    params = variables["params"]

    def logits_and_grads(m):
        def loss(p):
            out = m.apply({"params": p}, *batch)
            return (out * jnp.arange(VOCAB) / VOCAB).sum(), out

        return jax.jit(jax.value_and_grad(loss, has_aux=True))

    (_, plain_logits), plain_grads = logits_and_grads(model)(params)
    (_, remat_logits), remat_grads = logits_and_grads(build_model(tiny_config(remat=True)))(params)
    assert max_diff(remat_logits, plain_logits) < 1e-5
    grad_diff = max(jax.tree.leaves(jax.tree.map(max_diff, remat_grads, plain_grads)))
    grad_scale = max(float(jnp.abs(g).max()) for g in jax.tree.leaves(plain_grads))
    assert grad_diff < 1e-5 * grad_scale, (grad_diff, grad_scale)  # float32 relative tolerance

    stacked = {"params": stack_layer_params(params)}
    for cfg in (dict(scan=True), dict(scan=True, remat=True)):
        scanned = build_model(tiny_config(**cfg))
        shapes = jax.eval_shape(lambda r, m=scanned: init_variables(m, r), jax.random.key(0))
        assert jax.tree.map(lambda a: a.shape, shapes) == jax.tree.map(lambda a: a.shape, stacked)
        out = jax.jit(lambda v, m=scanned: m.apply(v, *batch))(stacked)
        assert max_diff(out, logits) < 1e-5, cfg


def test_batchnorm_stats_update_only_in_training(batch):
    images, enc, dec = batch
    model = build_model(tiny_config(norm="batch"))
    frozen = build_model(tiny_config(norm="frozen_batch"))
    variables = jax.jit(lambda r: init_variables(model, r))(jax.random.key(0, impl="rbg"))
    stats = variables["batch_stats"]

    @jax.jit
    def run(v, images):
        xs = (images, enc, dec)
        rngs = {"dropout": jax.random.key(1)}
        _, train_upd = model.apply(v, *xs, train=True, mutable=["batch_stats"], rngs=rngs)
        out, eval_upd = model.apply(v, *xs, train=False, mutable=["batch_stats"])
        _, frozen_upd = frozen.apply(v, *xs, train=True, mutable=["batch_stats"], rngs=rngs)
        return out, train_upd["batch_stats"], eval_upd["batch_stats"], frozen_upd["batch_stats"]

    stats_diff = lambda new: max(jax.tree.leaves(jax.tree.map(max_diff, stats, new)))
    out, train_stats, eval_stats, frozen_stats = run(variables, images)
    assert stats_diff(train_stats) > 1e-3
    assert stats_diff(eval_stats) == 0
    assert stats_diff(frozen_stats) == 0
    # Eval uses running statistics: an example's output does not depend on the rest of the batch.
    other, *_ = run(variables, images.at[1].set(-images[1]))
    assert max_diff(other[0], out[0]) < 1e-5
    assert max_diff(other[1], out[1]) > 1e-3


def test_param_partition_specs_shard_large_dims():
    model = build_model(get_model_config("base"))
    params = jax.eval_shape(lambda r: init_variables(model, r), jax.random.key(0))["params"]
    specs = param_partition_specs(params, axis_size=8)
    assert specs["token_embed"]["embedding"] == jax.sharding.PartitionSpec("fsdp", None)
    wi = specs["decoder"]["layer_0"]["ffn"]["wi"]
    assert wi["kernel"] == jax.sharding.PartitionSpec(None, "fsdp")  # [768, 3072]: ffn dim
    assert wi["bias"] == jax.sharding.PartitionSpec()  # small: replicated
    flat = jax.tree.leaves(jax.tree.map(lambda p, s: (p.shape, s), params, specs,
                                        is_leaf=lambda x: isinstance(x, jax.ShapeDtypeStruct)),
                           is_leaf=lambda x: isinstance(x, tuple))
    sharded = sum(np.prod(shape) for shape, spec in flat if "fsdp" in tuple(spec))
    assert sharded / sum(np.prod(shape) for shape, _ in flat) > 0.99


# -- relative-position bias (rel_pos_bias=True) ------------------------------------------------------

REL_TABLES = ("text_rel_pos", "image_rel_pos")


def _randomize_rel_tables(params, seed=1, only=None):
    """Tables start at zero (as OFA); give them values so every test below depends on them.
    `only`: (part, table name) to change just that one."""
    keys = iter(jax.random.split(jax.random.key(seed), 64))

    def change(path, leaf):
        names = tuple(getattr(k, "key", None) for k in path)
        hit = names[-1] in REL_TABLES if only is None else (names[0], names[-1]) == only
        return jax.random.normal(next(keys), leaf.shape) if hit else leaf

    return jax.tree_util.tree_map_with_path(change, params)


@pytest.fixture(scope="module")
def tiny_rel(batch):
    model = build_model(tiny_config(rel_pos_bias=True))
    zero_params = jax.jit(lambda r: init_variables(model, r))(jax.random.key(0, impl="rbg"))["params"]
    params = _randomize_rel_tables(zero_params)
    forward = jax.jit(lambda p, *xs: model.apply({"params": p}, *xs, train=False))
    return model, zero_params, params, forward, forward(params, *batch)


def test_rel_pos_buckets_and_index():
    rel = jnp.array([0, 1, -1, 127, 128, -128, 129, 1023, -1023, 5000])
    mid = TEXT_BUCKETS - 1
    assert text_rel_buckets(rel).tolist() == [mid, mid + 1, mid - 1, mid + 127, mid + 128, mid - 128,
                                              mid + 129, 2 * mid, 0, 2 * mid]  # exact to 128, then log
    far = text_rel_buckets(jnp.arange(1024))
    assert bool(jnp.all(jnp.diff(far) >= 0)) and int(far[-1]) == NUM_TEXT_REL - 1
    index = np.asarray(encoder_rel_index(2, 3, 4, 5))  # 2x3 image tokens on a 4-grid table, 5 text
    span = 7  # 2 * grid - 1
    centre = NUM_TEXT_REL + 3 * span + 3  # (dy, dx) = (0, 0)
    assert index.shape == (11, 11) and np.all(np.diag(index)[:6] == centre)
    assert index[4, 0] == centre + span + 1  # token 4 = (1, 1) vs token 0 = (0, 0)
    assert index[0, 5] == centre - span - 2  # (0, 0) vs (1, 2)
    assert np.all(index[6:, 6:] == np.asarray(text_rel_buckets(np.arange(5)[:, None] - np.arange(5))))
    zero_row = NUM_TEXT_REL + num_image_rel(4)
    assert np.all(index[:6, 6:] == zero_row) and np.all(index[6:, :6] == zero_row)


def test_rel_pos_bias_params_and_effect(tiny, tiny_rel, batch):
    _, variables, forward_plain, logits_plain = tiny
    model, zero_params, params, forward, logits = tiny_rel
    layer, dec_layer = zero_params["encoder"]["layer_0"], zero_params["decoder"]["layer_0"]
    grid = IMG // resnet_stride(1)  # 4x4 image tokens
    assert layer["text_rel_pos"].shape == (NUM_TEXT_REL, 4)
    assert layer["image_rel_pos"].shape == (num_image_rel(grid), 4)
    assert dec_layer["text_rel_pos"].shape == (NUM_TEXT_REL, 4) and "image_rel_pos" not in dec_layer
    # Zero tables (the init) leave the model exactly as without the option: same other params.
    assert max_diff(forward(zero_params, *batch), logits_plain) < 1e-6
    assert (summary.count_params(zero_params)["total"]
            - summary.count_params(variables["params"])["total"]) == 2 * (
                NUM_TEXT_REL * 4 + num_image_rel(grid) * 4) + 2 * NUM_TEXT_REL * 4
    # Each table is read: changing only it changes the logits.
    assert max_diff(logits, logits_plain) > 1e-2
    for only in [("encoder", "text_rel_pos"), ("encoder", "image_rel_pos"),
                 ("decoder", "text_rel_pos")]:
        changed = forward(_randomize_rel_tables(zero_params, seed=2, only=only), *batch)
        assert max_diff(changed, logits_plain) > 1e-3, only


def test_rel_pos_bias_causal_and_padding_invariant(tiny_rel, batch):
    _, _, params, forward, logits = tiny_rel
    images, enc, dec = batch
    t = 5
    changed = forward(params, images, enc, dec.at[:, t].set((dec[:, t] + 1) % VOCAB))
    assert max_diff(changed[:, :t], logits[:, :t]) < 1e-6
    assert max_diff(changed[:, t:], logits[:, t:]) > 1e-3
    padded = jnp.pad(enc, ((0, 0), (0, 5)))
    diff = max_diff(forward(params, images, padded, dec), logits)
    assert diff < 1e-5, f"padding changed the output by {diff}"
    assert max_diff(forward(params, images, padded.at[:, ENC_LEN:].set(7), dec), logits) > 1e-3


@pytest.mark.parametrize("cache_len", [DEC_LEN, DEC_LEN - 3])  # shorter cache: bias columns cut
def test_rel_pos_bias_cached_decoding_matches_full_forward(tiny_rel, batch, cache_len):
    model, _, params, _, logits = tiny_rel
    step_logits, _ = cached_decode(model, params, batch, cache_len)
    diff = max_diff(step_logits, logits[:, :cache_len])
    assert diff < 1e-5, f"cached vs full decoding max abs diff {diff}"  # measured ~1e-6


def test_rel_pos_bias_scan_remat_match_plain(tiny_rel, batch):
    _, _, params, _, logits = tiny_rel
    scanned = build_model(tiny_config(rel_pos_bias=True, scan=True, remat=True))
    stacked = stack_layer_params(params)
    shapes = jax.eval_shape(lambda r: init_variables(scanned, r), jax.random.key(0))["params"]
    assert jax.tree.map(lambda a: a.shape, shapes) == jax.tree.map(lambda a: a.shape, stacked)
    assert stacked["encoder"]["layers"]["image_rel_pos"].shape[0] == 2  # leading layer axis
    # Forward only (a second backward compile costs ~20 s here); remat's backward is generic and
    # covered by test_remat_and_scan_match_plain.
    out = jax.jit(lambda p: scanned.apply({"params": p}, *batch))(stacked)
    diff = max_diff(out, logits)
    assert diff < 1e-5, f"scan+remat vs plain max abs diff {diff}"


def test_patch_stem_keeps_the_stride_and_refuses_bad_inputs():
    """`stem='patch'` (one 4x4/4 conv) gives the conv stem's grid and channels from different stem
    weights, and refuses sides not divisible by 4 or an unknown stem."""
    x = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (2, 32, 32, 3)), jnp.float32)
    conv, patch = ResNet(depth=18, width=8, num_stages=2), ResNet(depth=18, width=8, num_stages=2, stem="patch")
    vc, vp = conv.init(jax.random.key(0), x), patch.init(jax.random.key(0), x)
    assert vp["params"]["stem_conv"]["kernel"].shape == (4, 4, 3, 8)
    assert vc["params"]["stem_conv"]["kernel"].shape == (7, 7, 3, 8)
    assert patch.apply(vp, x).shape == conv.apply(vc, x).shape == (2, 4, 4, 16)
    with pytest.raises(ValueError, match="divisible by 4"):
        patch.apply(vp, x[:, :30, :30])
    with pytest.raises(ValueError, match="unknown resnet stem"):
        ResNet(depth=18, width=8, num_stages=2, stem="pool").init(jax.random.key(0), x)
    assert get_model_config("huge").resnet_stem == "conv"  # what pretrained backbones have


def test_group_norm_groups_follow_gcd_with_channels():
    """`groups` caps GroupNorm's groups at gcd(groups, channels): at width 16 the default 32 is one
    channel per group (instance norm); groups=1 normalises all channels together (layer norm)."""
    from sinvig_jax.models.resnet import norm_layer

    class Norm(nn.Module):
        groups: int

        @nn.compact
        def __call__(self, x):
            return norm_layer("group", "n", x, train=True, dtype=jnp.float32, param_dtype=jnp.float32,
                              groups=self.groups)

    x = jax.random.normal(jax.random.key(0), (2, 4, 4, 16)) * jnp.arange(1, 17)  # channel scales differ
    y32 = np.asarray(Norm(32).apply(Norm(32).init(jax.random.key(1), x), x))
    y16 = np.asarray(Norm(16).apply(Norm(16).init(jax.random.key(1), x), x))
    y1 = np.asarray(Norm(1).apply(Norm(1).init(jax.random.key(1), x), x))
    np.testing.assert_allclose(y32, y16, atol=1e-6)  # gcd(32, 16) = 16 groups
    np.testing.assert_allclose(y32.std(axis=(1, 2)), 1.0, atol=1e-2)  # per channel
    assert not np.allclose(y1.std(axis=(1, 2)), 1.0, atol=0.1)  # one group keeps the channel scales
    np.testing.assert_allclose(y1.reshape(2, -1).std(-1), 1.0, atol=1e-2)
    cfg = get_model_config("tabletop_tiny")
    assert cfg.norm_groups == 32


@pytest.mark.parametrize("variant,size,stages", [("tabletop_tiny", 64, 3), ("tabletop_tiny", 96, 3),
                                                 ("tabletop_tiny", 64, 2), ("huge", 512, 3)])
def test_input_pipeline_image_grid_matches_the_model(variant, size, stages):
    """The input pipeline restates the grid side without JAX (grain workers); it must agree with the
    model's, or the region targets would index the wrong image tokens."""
    from sinvig_jax.input_pipeline import image_grid

    cfg = get_model_config(variant)
    cfg.image_size, cfg.resnet_stages = size, stages
    x = jax.ShapeDtypeStruct((1, size, size, 3), jnp.float32)
    feats = jax.eval_shape(lambda v, im: ResNet(depth=18, width=8, num_stages=stages).apply(v, im),
                           jax.eval_shape(ResNet(depth=18, width=8, num_stages=stages).init, jax.random.key(0), x), x)
    assert feats.shape[1] == feats.shape[2] == image_grid(cfg) == size // resnet_stride(stages)


def test_qk_norm_relu2_and_zero_init_out(batch):
    """The speed-run switches: zero-initialised output matrices and normed queries and keys in the model,
    whose cached decoder still matches its full forward (keys are normed before they are cached); the
    squared ReLU in the FFN; an unknown activation refused by name."""
    model = build_model(tiny_config(qk_norm=True, ffn_activation="relu2", zero_init_out=True, dropout=0.0,
                                    drop_path=0.0))
    params = jax.jit(lambda r: init_variables(model, r))(jax.random.key(0, impl="rbg"))["params"]
    leaves = {"/".join(str(k.key) for k in path): x for path, x in jax.tree_util.tree_leaves_with_path(params)}
    outs = [k for k in leaves if k.endswith(("self_attn/out/kernel", "cross_attn/out/kernel", "ffn/wo/kernel"))]
    assert len(outs) == 2 * 2 + 2 * 3  # 2 encoder layers (attention, FFN), 2 decoder layers (two attentions, FFN)
    assert all(not np.any(np.asarray(leaves[k])) for k in outs)
    norms = [k for k in leaves if k.endswith(("query_norm/scale", "key_norm/scale"))]
    assert len(norms) == 2 * (2 + 2 * 2) and not any(k.endswith("value_norm/scale") for k in leaves)
    # zero-initialised branches make each layer the identity at init: perturb the params so the cache
    # check sees attention at work
    rng = np.random.default_rng(3)
    params = jax.tree.map(lambda x: x + 0.05 * jnp.asarray(rng.normal(size=x.shape), x.dtype), params)
    logits = jax.jit(lambda p: model.apply({"params": p}, *batch, train=False))(params)
    step_logits, _ = cached_decode(model, params, batch, DEC_LEN)
    assert max_diff(step_logits, logits) < 1e-4

    from sinvig_jax.models.layers import FeedForward

    x = jnp.asarray(rng.normal(size=(2, 3, 8)), jnp.float32)
    ffn = FeedForward(16, activation="relu2")
    p = ffn.init(jax.random.key(1), x)["params"]
    expected = np.square(np.maximum(x @ p["wi"]["kernel"] + p["wi"]["bias"], 0)) @ p["wo"]["kernel"] + p["wo"]["bias"]
    np.testing.assert_allclose(ffn.apply({"params": p}, x), expected, rtol=1e-5, atol=1e-5)
    assert max_diff(FeedForward(16).apply({"params": p}, x), expected) > 1e-3  # GELU is another function
    with pytest.raises(ValueError, match=r"model.ffn_activation 'swish': expected one of \('gelu', 'relu2'\)"):
        FeedForward(16, activation="swish").init(jax.random.key(1), x)


def test_reply_embedding_gives_each_question_its_answer(tokenizer, capsys):
    """model.reply_embed: every token of an utterance gets the mean embedding of the next utterance
    (a question its answer), zero for the newest utterance and the header; the model adds it through a
    projection that starts at zero, so flipping an answer changes the question's encoding once the
    projection has moved. Without markers the model says what is missing; train fills them from the
    tokenizer, or refuses another tokenizer's."""
    import ml_collections

    from sinvig_jax import prompts
    from sinvig_jax.models.encdec import reply_means, utterance_index
    from sinvig_jax.train import resolve_turn_markers

    turns = [("is it red?", "no"), ("is it on the left?", "yes")]
    prompt = prompts.build_prompt("guesser", request="pass me the cup", turns=turns)
    ids = jnp.asarray(prompts.encode_prompt(tokenizer, prompt, 128))[None]
    markers = prompts.speaker_markers(tokenizer)
    embeds = jax.random.normal(jax.random.key(0), (1, ids.shape[1], 8))
    index = np.asarray(utterance_index(ids, markers))[0]
    pieces = [tokenizer.encode(f"{sp}: {u}") for sp, u in prompt.utterances]  # each utterance opens with its marker
    want_index = np.concatenate([np.full(len(p), i + 1) for i, p in enumerate(pieces)])
    start = ids.shape[1] - 1 - len(tokenizer.encode('"')) - len(want_index)  # the body ends with '"', EOS
    assert not index[:start].any() and (index[start + len(want_index):] == 5).all()  # header; closing quote, EOS
    np.testing.assert_array_equal(index[start:start + len(want_index)], want_index)
    reply = np.asarray(reply_means(embeds, ids, markers))[0]
    e = np.asarray(embeds)[0]
    for u in range(1, 5):  # utterance u carries the mean of utterance u + 1
        want = e[index == u + 1].mean(axis=0)
        got = reply[index == u]
        np.testing.assert_allclose(got, np.broadcast_to(want, got.shape), rtol=1e-5, atol=1e-6)
    assert not reply[index == 5].any() and not reply[index == 0].any()
    padded = jnp.pad(ids, ((0, 0), (0, 4)))
    with_pad = reply_means(jnp.pad(embeds, ((0, 0), (0, 4), (0, 0))), padded, markers)
    np.testing.assert_allclose(np.asarray(with_pad)[0, :ids.shape[1]], reply, rtol=1e-5, atol=1e-6)  # no pad in any

    short = ids[:, :1]  # a row shorter than the markers holds no utterance
    assert not np.asarray(utterance_index(short, markers)).any()
    assert not np.asarray(reply_means(embeds[:, :1], short, markers)).any()

    flipped = prompts.build_prompt("guesser", request="pass me the cup", turns=[("is it red?", "yes"), turns[1]])
    ids2 = jnp.asarray(prompts.encode_prompt(tokenizer, flipped, 128))[None]
    assert ids2.shape == ids.shape
    cfg = tiny_config(reply_embed=True, turn_markers=markers, vocab_size=tokenizer.vocab_size, max_enc_text_len=128)
    model = build_model(cfg)
    params = jax.jit(lambda r: init_variables(model, r))(jax.random.key(0))["params"]
    kernel = params["encoder"]["reply_proj"]["kernel"]
    assert kernel.shape == (32, 32) and not kernel.any()
    images = jnp.zeros((1, IMG, IMG, 3))

    def encode(p, t):  # -> (encoder output, what reply_proj added) at the first question's tokens
        (out, _), state = model.apply({"params": p}, images, t, method=model.encode,
                                      capture_intermediates=lambda mdl, _: mdl.name == "reply_proj")
        added = state["intermediates"]["encoder"]["reply_proj"]["__call__"][0]
        return out[:, -t.shape[1]:][0], added[0]

    moved_kernel = jax.random.normal(jax.random.key(1), (32, 32))
    moved = dict(params, encoder=dict(params["encoder"], reply_proj={"kernel": moved_kernel}))
    q1 = index == 2  # the first question's tokens: "agent: is it red?", the same in both prompts
    np.testing.assert_array_equal(np.asarray(ids)[0][q1], np.asarray(ids2)[0][q1])
    (out0, add0), (out1, add1) = (jax.jit(encode)(moved, t) for t in (ids, ids2))
    assert max_diff(add0[q1], add1[q1]) > 1e-2  # its answer ("no" / "yes") shows in the question's tokens
    np.testing.assert_allclose(add0[index == 4], add1[index == 4], atol=1e-6)  # the second question's is unchanged
    zero_out, zero_add = jax.jit(encode)(params, ids)
    assert not np.asarray(zero_add).any() and max_diff(zero_out, out0) > 1e-4  # starts at zero, and is used
    with pytest.raises(ValueError, match="model.reply_embed needs model.turn_markers"):
        init_variables(build_model(tiny_config(reply_embed=True)), jax.random.key(0))
    config = ml_collections.ConfigDict({"model": tiny_config(reply_embed=True), "tokenizer": {"path": "tok.model"}})
    resolve_turn_markers(config, tokenizer)
    assert [list(m) for m in config.model.turn_markers] == [list(m) for m in markers]
    resolve_turn_markers(config, tokenizer)  # the same tokenizer's: kept
    config.model.turn_markers = ((7, 8), (9, 8))
    with pytest.raises(ValueError, match=r"model.turn_markers \[\[7, 8\], \[9, 8\]\] are not this tokenizer's"):
        resolve_turn_markers(config, tokenizer)
    summary.main(["--config", "configs/tabletop_tiny.py", "--no_flops"])  # the default has it; no tokenizer read
    assert "parameters:" in capsys.readouterr().out


def test_saved_config_with_removed_switches_loads_the_same_model(tmp_path, caplog):
    """A checkpoint whose saved config still holds switches this version removed (config_lib.REMOVED_FIELDS,
    at their off values or, outside the model, on) loads: the fields are dropped with one warning line,
    and the model its config builds has the saved parameter tree. A removed model switch that was on
    cannot be rebuilt and is an error naming it."""
    import json
    import logging
    import re

    import ml_collections

    from configs import common
    from sinvig_jax import checkpoint as ckpt_lib
    from sinvig_jax import config_lib
    from tests.conftest import tiny_model_config

    config = common.base_config()
    config.model = tiny_model_config()
    model = build_model(config.model)
    params = jax.device_get(init_variables(model, jax.random.key(0))["params"])
    old = ml_collections.ConfigDict(json.loads(config.to_json_best_effort()))  # as an older version saved it
    with old.ignore_type():
        old.data.hflip, old.data.negation_guesser_weight, old.data.near_words = 0.5, 1.0, "labels"
        old.train.task_loss_weights, old.train.ema_decay, old.optim.muon_weight_decay = {}, 0.0, 0.05
        old.model.update(config_lib.REMOVED_MODEL_FIELDS)  # every removed model switch, off
    ckpt = ckpt_lib.Checkpointer(str(tmp_path), keep=1)
    ckpt.save(1, {"params": params}, {}, old)
    ckpt.wait()
    with caplog.at_level(logging.WARNING, logger="sinvig_jax.config_lib"):
        saved = ckpt.saved_config(1)
    ckpt.close()
    assert "hflip" not in saved["data"] and "muon_weight_decay" not in saved["optim"]
    assert not set(config_lib.REMOVED_MODEL_FIELDS) & set(saved["model"])
    assert caplog.text.count("dropping removed config fields") == 1
    assert "data.hflip=0.5" in caplog.text and "optim.muon_weight_decay=0.05" in caplog.text
    loaded, variables, step = ckpt_lib.load_for_inference(str(tmp_path))
    assert step == 1 and "task_loss_weights" not in loaded.train and "near_words" not in loaded.data
    rebuilt = jax.eval_shape(lambda: init_variables(build_model(loaded.model), jax.random.key(0))["params"])
    assert jax.tree.structure(rebuilt) == jax.tree.structure(variables["params"])
    assert jax.tree.map(lambda a: a.shape, rebuilt) == jax.tree.map(lambda a: a.shape, variables["params"])
    # a removed model switch that was on is refused by name; the JSON form of an empty tuple is off
    assert "context_close" not in config_lib.drop_removed({"model": {"context_close": []}}, "ckpt")["model"]
    for key, on in (("turn_embed", 16), ("attribute_heads", "image"), ("context_close", [3])):
        with pytest.raises(config_lib.ConfigError, match=re.escape(f"ckpt: its config has model.{key}={on!r}, a")):
            config_lib.drop_removed({"model": {key: on}}, "ckpt")
