"""Trainer: the same first steps on 1 device, data-parallel over 8 and FSDP over 8 (fake CPU devices);
parameters really sharded under FSDP; optimiser details; non-finite loss handling."""

import functools

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest
from jax.sharding import NamedSharding

from configs import common
from sinvig_jax import input_pipeline as ip
from sinvig_jax import losses, optim, train
from sinvig_jax.models import build_model, encdec, get_model_config
from tests.conftest import persistent_compile_cache

pytestmark = pytest.mark.skipif(jax.device_count() < 8, reason="needs 8 (fake) devices: see tests/conftest.py")


def tiny_config(**mesh) -> ml_collections.ConfigDict:
    c = common.base_config()
    m = get_model_config("tabletop_tiny")
    m.update(d_model=32, num_heads=2, enc_layers=1, dec_layers=1, ffn_dim=64, resnet_width=8, resnet_stages=2,
             image_size=16, max_enc_text_len=12, max_dec_len=6, vocab_size=1104, dropout=0.0, drop_path=0.0,
             dtype="float32")
    c.model = m
    c.optim.lr = 1e-2
    c.optim.warmup_frac = 0.0
    c.train.total_steps = 10
    c.train.label_smoothing = 0.1
    c.mesh.update(mesh)
    return c


def synthetic_batches(n: int, bs: int = 8, seed: int = 0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        dec = rng.integers(4, 1104, (bs, 6)).astype(np.int32)
        yield {"image": rng.uniform(-1, 1, (bs, 16, 16, 3)).astype(np.float32),
               "enc_tokens": rng.integers(4, 1104, (bs, 12)).astype(np.int32),
               "dec_inputs": np.concatenate([np.ones((bs, 1), np.int32), dec[:, :-1]], 1),
               "dec_targets": dec, "task_id": rng.integers(0, 6, bs).astype(np.int32)}


def run_steps(config, n=3):
    """n train steps on synthetic batches; with several processes (tests/multihost_worker.py) each feeds
    its contiguous share of every batch's rows, as the trainer's hosts do. (losses, final state)."""
    pid, nproc = jax.process_index(), jax.process_count()
    mesh = train.make_mesh(config.mesh)
    model = build_model(config.model)
    tx, schedule = optim.make_optimizer(config.optim, config.train.total_steps)
    init_fn = lambda r: train.init_state(model, tx, config, r)  # noqa: E731
    abstract = jax.eval_shape(init_fn, jax.random.key(0))
    shardings = train.state_shardings(abstract, mesh)
    state = jax.jit(init_fn, out_shardings=shardings)(jax.random.key(0))
    bsh = train.batch_sharding(mesh)
    step = jax.jit(train.make_train_step(model, tx, schedule, config), in_shardings=(shardings, bsh),
                   out_shardings=(shardings, None), donate_argnums=0)
    losses = []
    for b in synthetic_batches(n):
        rows = len(b["image"]) // nproc
        local = {k: v[pid * rows:(pid + 1) * rows] for k, v in b.items()}
        state, m = step(state, {k: jax.make_array_from_process_local_data(bsh, v) for k, v in local.items()})
        losses.append(float(m["loss"]))
    return losses, state


@functools.cache
def one_device_losses() -> tuple[float, ...]:
    """run_steps on a 1-device mesh (make_mesh restricted to the first device)."""
    orig = train.make_mesh
    train.make_mesh = lambda mc, devices=None: orig(mc, jax.devices()[:1])
    try:
        return tuple(run_steps(tiny_config(data=1, fsdp=1))[0])
    finally:
        train.make_mesh = orig


def test_data_parallel_and_fsdp_match_one_device():
    base = list(one_device_losses())
    dp, _ = run_steps(tiny_config(data=-1, fsdp=1))
    fsdp, state = run_steps(tiny_config(data=1, fsdp=-1))
    assert base[0] > base[-1]  # it learns something on repeated random data: loss moves
    # Reductions run in a different order across devices: tolerance 1e-4 relative.
    np.testing.assert_allclose(dp, base, rtol=1e-4)
    np.testing.assert_allclose(fsdp, base, rtol=1e-4)
    # FSDP really shards: the embedding table (and every array above the size threshold) is split 8 ways.
    emb = state.params["token_embed"]["embedding"]
    assert isinstance(emb.sharding, NamedSharding) and "fsdp" in tuple(emb.sharding.spec)
    assert emb.addressable_shards[0].data.shape[0] * 8 == emb.shape[0] or \
        emb.addressable_shards[0].data.shape[1] * 8 == emb.shape[1]
    big = [x for x in jax.tree.leaves(state.params) if x.size >= 2**14]  # the rule's size threshold
    assert len(big) >= 1 and all("fsdp" in tuple(x.sharding.spec) for x in big)
    # Adam moments follow the parameters' sharding.
    mu = [x for x in jax.tree.leaves(state.opt_state) if hasattr(x, "sharding") and x.ndim == 2]
    assert any("fsdp" in tuple(x.sharding.spec) for x in mu)


def test_two_processes_match_one_device():
    """Multi-host for real: two processes (1 CPU device each) joined by jax.distributed with gloo
    collectives, each feeding its half of every batch, take the same 3 steps as one device."""
    import json
    import os
    import socket
    import subprocess
    import sys

    base = list(one_device_losses())
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    from tests.conftest import _xla_flags

    env = {**os.environ, "XLA_FLAGS": _xla_flags("--xla_force_host_platform_device_count=1"), "JAX_PLATFORMS": "cpu"}
    procs = [subprocess.Popen([sys.executable, os.path.join(root, "tests", "multihost_worker.py"),
                               f"localhost:{port}", "2", str(i)], cwd=root, env=env, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE) for i in range(2)]
    outs = []
    for p in procs:
        try:
            out, err = p.communicate(timeout=240)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
        assert p.returncode == 0, err[-3000:]
        outs.append(json.loads(out.strip().splitlines()[-1]))
    assert sorted(o["process"] for o in outs) == [0, 1]
    for o in outs:
        assert o["processes"] == 2 and o["devices"] == 2 and o["finite"]
        assert o["agreed"] == 100  # train_budget.process0_value: process 0's value in both
        np.testing.assert_allclose(o["losses"], base, rtol=1e-4)


def test_enable_compile_cache_keeps_one_already_in_use(tmp_path):
    from jax.experimental.compilation_cache import compilation_cache

    keys = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")
    before = {k: getattr(jax.config, k) for k in keys}
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        d = train.enable_compile_cache(str(tmp_path / "cache"))
        assert d == str(tmp_path / "cache") and (tmp_path / "cache").is_dir()
        assert jax.config.jax_compilation_cache_dir == d
        assert train.enable_compile_cache(str(tmp_path / "other")) == d  # the process's cache stays
        assert not (tmp_path / "other").exists()
    finally:
        for k, v in before.items():
            jax.config.update(k, v)
        compilation_cache.reset_cache()


def test_mesh_errors():
    with pytest.raises(ValueError, match="does not match"):
        train.make_mesh(ml_collections.ConfigDict({"data": 3, "fsdp": 1}))
    assert dict(train.make_mesh(ml_collections.ConfigDict({"data": 2, "fsdp": -1})).shape) == {"data": 2, "fsdp": 4}


def test_weight_decay_mask_and_schedule():
    # scanned layers: norms and biases have a leading layer axis, so the mask goes by name, not ndim
    params = {"dense": {"kernel": jnp.ones((2, 2)), "bias": jnp.ones(2)}, "ln": {"scale": jnp.ones(2)},
              "layers": {"ln": {"scale": jnp.ones((3, 2))}, "attn": {"head_scale": jnp.ones((3, 4)),
                                                                   "kernel": jnp.ones((3, 2, 2))}}}
    mask = optim.decay_mask(params)
    assert mask["dense"]["kernel"] and not mask["dense"]["bias"] and not mask["ln"]["scale"]
    assert not mask["layers"]["ln"]["scale"] and not mask["layers"]["attn"]["head_scale"]
    assert mask["layers"]["attn"]["kernel"]
    c = common.base_config().optim
    c.lr, c.warmup_frac, c.schedule = 1.0, 0.1, "polynomial"
    s = optim.learning_rate_schedule(c, 100)
    assert float(s(0)) == 0.0 and abs(float(s(10)) - 1.0) < 1e-6 and abs(float(s(55)) - 0.5) < 1e-6
    assert float(s(100)) < 1e-6


def test_schedule_is_optaxs_and_takes_traced_numbers():
    c = common.base_config().optim
    c.lr, c.warmup_frac, c.end_lr_frac = 2e-3, 0.03, 0.1
    for kind in ("cosine", "polynomial", "constant"):
        c.schedule = kind
        warmup = max(1, round(0.03 * 1700))
        decay = {"cosine": optax.cosine_decay_schedule(2e-3, 1700 - warmup, alpha=0.1),
                 "polynomial": optax.polynomial_schedule(2e-3, 2e-4, power=1.0, transition_steps=1700 - warmup),
                 "constant": optax.constant_schedule(2e-3)}[kind]
        ref = optax.join_schedules([optax.linear_schedule(0.0, 2e-3, warmup), decay], [warmup])
        s = optim.learning_rate_schedule(c, 1700)
        traced = jax.jit(lambda step, hp: optim.learning_rate_schedule(c, 0, hp)(step))
        for step in (0, 1, 25, 50, 51, 52, 400, 1699, 1700, 2000):
            np.testing.assert_allclose(float(s(step)), float(ref(step)), rtol=1e-5, atol=1e-9)
            np.testing.assert_allclose(float(traced(step, optim.hparams(c, 1700))), float(ref(step)),
                                       rtol=1e-5, atol=1e-9)


def test_one_compiled_step_for_every_rate_and_length(tmp_path):
    """With optim.hparams as arguments the lowered step is the same program for another rate, Muon rate,
    weight decay, warmup or length (the trainer's compiles are shared by a sweep's arms: the second config's
    step loads from the persistent cache), and gives the losses of the step with those numbers as constants."""
    texts, results = [], []
    with persistent_compile_cache(str(tmp_path / "cache")):
        for lr, muon_lr, wd, warmup, total in ((1e-2, 0.02, 0.01, 0.0, 10), (3e-3, 0.05, 0.3, 0.2, 40)):
            config = tiny_config(data=1, fsdp=1)
            config.optim.update(name="muon", lr=lr, muon_lr=muon_lr, weight_decay=wd, warmup_frac=warmup)
            model = build_model(config.model)
            tx, schedule = optim.make_optimizer(config.optim, total)
            state = jax.jit(lambda r: train.init_state(model, tx, config, r))(jax.random.key(0))  # noqa: B023
            step = jax.jit(train.make_train_step(model, tx, schedule, config))
            hp = optim.hparams(config.optim, total)
            batches = list(synthetic_batches(3))
            texts.append(step.lower(state, batches[0], hp).as_text())
            traced, const = state, state
            for k, b in enumerate(batches):
                traced, m_traced = step(traced, b, hp)
                np.testing.assert_allclose(float(m_traced["lr"]), float(schedule(k)), rtol=1e-6)
                if warmup:  # the constants' program (a compile of its own) for the config with a warmup
                    const, m_const = step(const, b)
                    np.testing.assert_allclose(float(m_traced["loss"]), float(m_const["loss"]), rtol=1e-5)
            results.append(float(m_traced["loss"]))
    assert texts[0] == texts[1]
    assert results[0] != results[1]


def test_muon_matrices_and_masked_decay():
    dims = optim.MuonDimensionNumbers
    params = {"encoder": {"layer_0": {"attn": {"query": {"kernel": jnp.ones((8, 2, 4)), "bias": jnp.ones((2, 4))},
                                               "out": {"kernel": jnp.ones((2, 4, 8))}},
                                      "ffn": {"wi": {"kernel": jnp.ones((8, 16))}}},
                          "layers": {"ffn": {"wo": {"kernel": jnp.ones((3, 16, 8))}}}},  # scanned: [L, ...]
              "resnet": {"conv1": {"kernel": jnp.ones((3, 3, 2, 4))}},
              "token_embed": {"embedding": jnp.full((10, 8), 2.0)}, "ln": {"scale": jnp.ones(8)}}
    d = optim.muon_dimension_numbers(params)
    assert d["encoder"]["layer_0"]["attn"]["query"]["kernel"] == dims((0,), (1, 2))
    assert d["encoder"]["layer_0"]["attn"]["out"]["kernel"] == dims((0, 1), (2,))
    assert d["encoder"]["layer_0"]["ffn"]["wi"]["kernel"] == dims((0,), (1,))
    assert d["encoder"]["layers"]["ffn"]["wo"]["kernel"] == dims((1,), (2,))  # the layer axis is a batch axis
    assert d["resnet"]["conv1"]["kernel"] == dims((0, 1, 2), (3,))
    assert d["token_embed"]["embedding"] is None and d["ln"]["scale"] is None
    assert d["encoder"]["layer_0"]["attn"]["query"]["bias"] is None

    c = common.base_config().optim
    c.update(name="muon", lr=0.1, muon_lr=0.5, warmup_frac=0.0, schedule="constant", weight_decay=0.5,
             clip_norm=0.0)
    tx, _ = optim.make_optimizer(c, 10)
    rng = np.random.default_rng(0)
    grads = jax.tree.map(lambda p: jnp.asarray(rng.normal(size=p.shape), jnp.float32), params)
    _, state = tx.update(grads, tx.init(params), params)  # step 0 is the warmup's first, at rate 0
    updates, _ = tx.update(grads, state, params)
    # Muon's update of a matrix is orthogonalised: its singular values are all about equal (Newton-Schulz
    # is approximate), and scaled by muon_lr, not lr
    sv = np.linalg.svd(np.asarray(updates["encoder"]["layer_0"]["ffn"]["wi"]["kernel"]), compute_uv=False)
    assert sv.max() / sv.min() < 2.0 and 0.1 < sv.mean() < 1.0
    # AdamW's side: the embedding is decayed (lr * wd * param on top of Adam's step), the norm scale not
    zero = jax.tree.map(jnp.zeros_like, grads)
    _, state = tx.update(zero, tx.init(params), params)
    updates, _ = tx.update(zero, state, params)
    np.testing.assert_allclose(np.asarray(updates["token_embed"]["embedding"]), -0.1 * 0.5 * 2.0, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(updates["ln"]["scale"]), 0.0)
    with pytest.raises(ValueError, match="unknown optim.name"):
        optim.make_optimizer(ml_collections.ConfigDict({**c.to_dict(), "name": "sgd"}), 10)


def test_benchmarks_count_the_newton_schulz_iterations_that_xla_counts_once():
    from benchmarks.bench_train import uncounted_loop_flops

    ffn = {"wi": {"kernel": jnp.ones((16, 32))}, "wo": {"kernel": jnp.ones((32, 16))}}
    params = {"encoder": {"layer_0": {"ffn": ffn}}, "token_embed": {"embedding": jnp.ones((10, 16))}}
    c = common.base_config()
    c.optim.name = "muon"
    # per iteration and matrix (rows m <= cols n after Muon's transpose): X X^T, A A and B X, 4 m^2 n + 2 m^3
    body = 2 * (4 * 16 ** 2 * 32 + 2 * 16 ** 3)
    got = uncounted_loop_flops(c, params)
    assert 0.95 * 4 * body < got < 1.1 * 4 * body  # 5 iterations, 4 of them left out of XLA's count
    c.optim.name = "adamw"
    assert uncounted_loop_flops(c, params) == 0.0


def test_nonfinite_step_not_applied():
    config = tiny_config(data=1, fsdp=1)
    model = build_model(config.model)
    tx, schedule = optim.make_optimizer(config.optim, 10)
    state = jax.jit(lambda r: train.init_state(model, tx, config, r))(jax.random.key(0))
    batch = next(synthetic_batches(1))
    batch["image"][0, 0, 0, 0] = np.nan
    new, m = jax.jit(train.make_train_step(model, tx, schedule, config))(state, batch)
    assert not np.isfinite(float(m["loss"]))
    assert int(new.nonfinite) == 1 and int(new.step) == 1
    np.testing.assert_array_equal(np.asarray(new.params["token_embed"]["embedding"]),
                                  np.asarray(state.params["token_embed"]["embedding"]))


def test_muon_ns_steps_reach_optax():
    params = {"encoder": {"layer_0": {"ffn": {"wi": {"kernel": jnp.asarray(
        np.random.default_rng(0).normal(size=(8, 16)), jnp.float32)}}}}}
    grads = jax.tree.map(lambda p: jnp.sin(3 * p), params)
    out = {}
    for ns in (3, 5):
        c = common.base_config().optim
        c.update(name="muon", warmup_frac=0.0, schedule="constant", clip_norm=0.0, muon_ns_steps=ns)
        tx, _ = optim.make_optimizer(c, 10)
        state = tx.update(grads, tx.init(params), params)[1]
        out[ns] = np.asarray(tx.update(grads, state, params)[0]["encoder"]["layer_0"]["ffn"]["wi"]["kernel"])
    # fewer iterations leave the singular values further from 1: another update, of the same size
    assert not np.allclose(out[3], out[5], atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(out[3]), np.linalg.norm(out[5]), rtol=0.3)


def test_bin_soft_targets():
    t = jnp.array([[10, 504, 1500, 0]])
    d = losses.bin_soft_targets(t, 1536, 3.0)
    np.testing.assert_allclose(np.asarray(d.sum(-1)), 1.0, rtol=1e-6)
    assert int(jnp.argmax(d[0, 1])) == 504 and float(d[0, 1, 503]) == pytest.approx(float(d[0, 1, 505]))
    assert float(d[0, 1, :4].sum()) == 0.0 and float(d[0, 1, 1004:].sum()) == 0.0  # bins only
    assert float(d[0, 2, 1500]) == 1.0  # text tokens stay one-hot
    # a target near the first bin is renormalised within the bins
    assert float(d[0, 0, 4:1004].sum()) == pytest.approx(1.0)
    # a near miss costs less than a far one
    logits_near = jnp.full((1, 1, 1536), -10.0).at[0, 0, 506].set(10.0)
    logits_far = jnp.full((1, 1, 1536), -10.0).at[0, 0, 900].set(10.0)
    w = jnp.ones((1, 1))
    near, _ = losses.cross_entropy(logits_near, t[:, 1:2], w, 0.0, 3.0)
    far, _ = losses.cross_entropy(logits_far, t[:, 1:2], w, 0.0, 3.0)
    assert float(near[0, 0]) < float(far[0, 0])


def test_smooth_bin_init_is_smooth():
    from sinvig_jax.models.encdec import smooth_bin_embedding_init

    init = smooth_bin_embedding_init(jax.nn.initializers.normal(0.1))
    table = np.asarray(init(jax.random.key(0), (1200, 64)))
    bins = table[4:1004]
    cos = lambda a, b: float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))  # noqa: E731
    assert cos(bins[500], bins[501]) > 0.99 and cos(bins[500], bins[900]) < 0.5
    np.testing.assert_allclose(np.linalg.norm(bins, axis=-1), np.linalg.norm(bins[0]), rtol=1e-4)


def test_region_losses_on_crafted_logits():
    v, nb = 10, 20
    words = jnp.array([[[3, 4], [0, 0]]])  # cell 0: two pieces; cell 1: none
    bins = jnp.array([[[5, 6, 7, 8], [-1, -1, -1, -1]]])
    word_logits = jnp.zeros((1, 2, v)).at[0, 0, 3].set(100.0).at[0, 1, 5].set(100.0)
    bin_logits = jax.nn.one_hot(jnp.array([[[5, 6, 7, 9], [0, 0, 0, 0]]]), nb) * 100.0
    target_logits = jnp.array([[0.0, 0.0]])  # the pointer: uniform over the two cells
    out = losses.region_losses(word_logits, bin_logits, target_logits, words, bins, jnp.array([1]), 0.0)
    # cell 0 puts all mass on piece 3: loss (0 + 100) / 2 for the bag {3, 4}; cell 1 is not counted
    np.testing.assert_allclose(float(out["word_loss"]), 50.0, rtol=1e-5)
    assert float(out["word_acc"]) == 1.0
    np.testing.assert_allclose(float(out["box_loss"]), 100.0 / 4, rtol=1e-5)  # one coordinate wrong
    np.testing.assert_allclose(float(out["bin_err"]), 1.0 / 4)
    np.testing.assert_allclose(float(out["target_loss"]), np.log(2.0), rtol=1e-5)
    none = losses.region_losses(word_logits, bin_logits, target_logits, words, bins, jnp.array([-1]), 0.0)
    assert float(none["target_loss"]) == 0.0  # no example with a target cell: nothing counted
    assert float(out["target_n"]) == 1.0 and float(none["target_n"]) == 0.0


def test_select_region_cells_keeps_the_losses_of_the_full_grid():
    words = np.zeros((2, 4, 2), np.int32)
    bins = np.full((2, 4, 4), -1, np.int32)
    words[0, 1], bins[0, 1] = (5, 6), (1, 2, 3, 4)  # example 0: cells 1 and 3 hold objects
    bins[0, 3] = (10, 20, 30, 40)  # (an object without words still has a box)
    for c in (0, 1, 2):  # example 1: cells 0, 1, 2
        words[1, c], bins[1, c] = (7 + c, 0), (c, c, c + 5, c + 5)
    cells, w3, b3, dropped = losses.select_region_cells(jnp.asarray(words), jnp.asarray(bins), 3)
    assert np.asarray(cells).tolist()[1] == [0, 1, 2] and np.asarray(cells).tolist()[0][:2] == [1, 3]
    assert float(dropped) == 0.0 and np.asarray(b3)[0, 2].tolist() == [-1] * 4  # the padding cell is empty
    assert not np.asarray(w3)[0, 2].any()
    rng = np.random.default_rng(0)
    wl, bl, tl = rng.normal(size=(2, 4, 12)), rng.normal(size=(2, 4, 4, 50)), rng.normal(size=(2, 4))
    full = losses.region_losses(jnp.asarray(wl), jnp.asarray(bl), jnp.asarray(tl), words, bins, jnp.array([1, 2]), 2.0)
    take = lambda x: np.take_along_axis(x, np.asarray(cells).reshape(2, 3, *[1] * (x.ndim - 2)), 1)  # noqa: E731
    sub = losses.region_losses(jnp.asarray(take(wl)), jnp.asarray(take(bl)), jnp.asarray(tl), w3, b3,
                              jnp.array([1, 2]), 2.0)
    for k in full:
        np.testing.assert_allclose(float(sub[k]), float(full[k]), rtol=1e-6, err_msg=k)
    # fewer cells than objects: the first two of example 1 are kept, one of five objects is left out
    cells2, _, _, dropped2 = losses.select_region_cells(jnp.asarray(words), jnp.asarray(bins), 2)
    assert np.asarray(cells2).tolist() == [[1, 3], [0, 1]] and abs(float(dropped2) - 1 / 5) < 1e-6


def test_candidate_loss_on_crafted_logits():
    cands = jnp.array([[1, 0, -1], [-1, -1, -1], [0, 0, 1]])  # row 1: nothing labelled
    logits = jnp.array([[2.0, -2.0, 50.0], [9.0, 9.0, 9.0], [0.5, -1.0, -3.0]])
    out = losses.candidate_loss(logits, cands)
    sp = lambda x: np.log1p(np.exp(x))  # noqa: E731  softplus: the BCE of logit x against label 0 is sp(x)
    expected = (sp(-2.0) + sp(-2.0) + sp(0.5) + sp(-1.0) + sp(3.0)) / 5
    np.testing.assert_allclose(float(out["cand_loss"]), expected, rtol=1e-5)
    np.testing.assert_allclose(float(out["cand_acc"]), 3 / 5)  # row 2: cell 0 and cell 2 wrong
    np.testing.assert_allclose(float(out["cand_exact"]), 1 / 2)  # of the two labelled rows, row 0
    assert float(out["cand_n"]) == 5.0


def test_relation_losses_and_their_cells_on_crafted_targets():
    # one example, three cells: cell 0 ranks (1st, 3rd), cell 1 holds no object, cell 2 ranks (2nd, 1st)
    rank = jnp.array([[[0, 2], [-1, -1], [1, 0]]], jnp.int32)
    rank_logits = jnp.zeros((1, 3, 2, 4)).at[0, 0, 0, 0].set(5.0).at[0, 2, :, 3].set(5.0)  # 1 of 4 right
    near = jnp.array([[[7, 0], [0, 0], [0, 0]]], jnp.int32)  # only cell 0 is nearest to something
    near_logits = jnp.zeros((1, 3, 10)).at[0, 0, 7].set(2.0)
    out = losses.relation_losses(rank_logits, near_logits, rank, near)
    lse = np.log(np.exp(5.0) + 3)
    expected = ((lse - 5.0) + np.log(4.0) + lse + lse) / 4  # cell 0 left and right, cell 2 left and right
    np.testing.assert_allclose(float(out["rank_loss"]), expected, rtol=1e-5)
    np.testing.assert_allclose(float(out["rank_acc"]), 1 / 4)
    np.testing.assert_allclose(float(out["near_loss"]), np.log(np.exp(2.0) + 9) - 2.0, rtol=1e-5)
    assert float(out["near_acc"]) == 1.0
    # on the region heads' cells: a padding cell (empty) gets no targets whatever it holds
    batch = {"region_rank": rank, "region_near": near, "region_words": jnp.array([[[5], [0], [6]]]),
             "region_bins": jnp.array([[[1, 1, 2, 2], [-1] * 4, [3, 3, 4, 4]]])}
    r, n = losses.relation_cell_targets(batch, jnp.array([[2, 0, 1]], jnp.int32))
    assert r.tolist() == [[[1, 0], [0, 2], [-1, -1]]] and n.tolist() == [[[0, 0], [7, 0], [0, 0]]]
    r_all, _ = losses.relation_cell_targets(batch, None)
    assert r_all is rank


def test_region_log_row_leaves_out_metrics_a_batch_did_not_measure():
    m = {"loss": 3.0, "region_word_acc": 0.9, "region_box_loss": 4.0, "region_target_acc": 0.0,
         "region_target_loss": 0.0, "region_target_n": 0.0, "region_cand_acc": 0.75, "region_cand_loss": 0.3,
         "region_cand_exact": 0.5, "region_cand_n": 12.0}
    row = losses.region_log_row(m)  # a batch with candidate labels and no pointer targets
    assert row == {"train/region_word_acc": 0.9, "train/region_box_loss": 4.0, "train/region_cand_acc": 0.75,
                   "train/region_cand_loss": 0.3, "train/region_cand_exact": 0.5}
    both = losses.region_log_row({**m, "region_target_n": 3.0, "region_cand_n": 0.0})
    assert set(both) == {"train/region_word_acc", "train/region_box_loss", "train/region_target_acc",
                         "train/region_target_loss"}


def region_batch(seed: int = 0, grid: int = 2) -> dict[str, np.ndarray]:
    """A synthetic batch with the region, candidate and relation heads' targets (tiny_config's 2x2 grid)."""
    batch = next(synthetic_batches(1, seed=seed))
    rng = np.random.default_rng(seed)
    batch["region_words"] = rng.integers(0, 1104, (8, grid * grid, 4)).astype(np.int32)
    batch["region_bins"] = rng.integers(-1, 1000, (8, grid * grid, 4)).astype(np.int32)
    batch["target_cell"] = rng.integers(-1, grid * grid, 8).astype(np.int32)
    batch["region_cands"] = rng.integers(-1, 2, (8, grid * grid)).astype(np.int32)
    batch["region_rank"] = rng.integers(-1, ip.RELATION_RANKS, (8, grid * grid, 2)).astype(np.int32)
    batch["region_near"] = rng.integers(0, 1104, (8, grid * grid, 4)).astype(np.int32)
    return batch


def test_one_compiled_step_for_every_loss_weight():
    """With losses.loss_hparams in the step's hp the region, candidate and relation weights are
    inputs: two arms of a weight sweep lower to the same program, and each gives the loss of the step
    with its weights as constants. A negative or non-finite weight is refused by name."""
    texts, arm_losses = [], []
    for cand, rel in ((1.0, 1.0), (3.0, 0.5)):
        config = tiny_config(data=1, fsdp=1)
        config.model.update(region_heads=True, candidate_head=True, relation_head=True)
        config.train.update(candidate_loss_weight=cand, relation_loss_weight=rel)
        model = build_model(config.model)
        tx, schedule = optim.make_optimizer(config.optim, 10)
        state = jax.jit(lambda r: train.init_state(model, tx, config, r))(jax.random.key(0))  # noqa: B023
        step = jax.jit(train.make_train_step(model, tx, schedule, config))
        hp = optim.hparams(config.optim, 10) | losses.loss_hparams(config)
        batch = region_batch()
        texts.append(step.lower(state, batch, hp).as_text())
        traced, const = step(state, batch, hp)[1]["loss"], step(state, batch)[1]["loss"]
        np.testing.assert_allclose(float(traced), float(const), rtol=1e-6)
        arm_losses.append(float(traced))
    assert texts[0] == texts[1]
    assert arm_losses[0] != arm_losses[1]
    for key, bad in (("candidate_loss_weight", -1.0), ("region_loss_weight", float("nan"))):
        config = tiny_config(data=1, fsdp=1)
        config.train[key] = bad
        with pytest.raises(ValueError, match=f"train.{key} must be finite and >= 0"):
            losses.loss_hparams(config)


def test_region_heads_train_and_leave_inference_unchanged():
    config = tiny_config(data=1, fsdp=1)
    config.model.region_heads = True
    config.model.candidate_head = True
    config.model.relation_head = True
    model = build_model(config.model)
    tx, schedule = optim.make_optimizer(config.optim, 10)
    state = jax.jit(lambda r: train.init_state(model, tx, config, r))(jax.random.key(0))
    assert {"region_box_proj", "region_cand_proj", "region_rank_proj", "region_near_proj"} <= set(state.params)
    batch = region_batch()
    grid = 16 // 8
    step = jax.jit(train.make_train_step(model, tx, schedule, config))
    new, m = step(*step(state, batch)[:1], batch)  # two steps: the schedule's lr is 0 at step 0
    assert np.isfinite(float(m["loss"]))
    assert min(float(m[f"region_{k}_loss"]) for k in ("word", "box", "target", "cand", "rank", "near")) > 0
    for head in ("region_box_proj", "region_cand_proj", "region_rank_proj", "region_near_proj"):  # trained
        assert np.abs(np.asarray(new.params[head]["kernel"]) - np.asarray(state.params[head]["kernel"])).max() > 0
    # the plain forward (inference) is the same model: same logits as forward_with_regions
    args = (batch["image"], batch["enc_tokens"], batch["dec_inputs"])
    # jitted: the first eager apply of a model dispatches (and compiles) each of its primitives, 3x slower
    regions = jax.jit(lambda p, *a, cells=None: model.apply({"params": p}, *a, method=model.forward_with_regions,
                                                            region_cells=cells))
    plain = jax.jit(lambda p, *a: model.apply({"params": p}, *a))(new.params, *args)
    logits, words, bins, target, cand, rank, near = regions(new.params, *args)
    np.testing.assert_allclose(np.asarray(plain), np.asarray(logits), rtol=1e-5, atol=1e-5)
    assert words.shape == (8, grid * grid, 1104) and bins.shape == (8, grid * grid, 4, 1000)
    assert target.shape == (8, grid * grid) and cand.shape == (8, grid * grid)
    assert encdec.RELATION_RANKS == ip.RELATION_RANKS  # the model keeps its own copy (no data-stack import)
    assert rank.shape == (8, grid * grid, 2, ip.RELATION_RANKS) and near.shape == (8, grid * grid, 1104)
    # on chosen cells (train.region_cells): those cells' word and box logits, the pointer over all
    cells = jnp.array([[3, 0]] * 8, jnp.int32)
    _, w2, b2, t2, _, r2, n2 = regions(new.params, *args, cells=cells)
    np.testing.assert_allclose(np.asarray(r2), np.asarray(rank)[:, [3, 0]], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(n2), np.asarray(near)[:, [3, 0]], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(w2), np.asarray(words)[:, [3, 0]], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(b2), np.asarray(bins)[:, [3, 0]], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(t2), np.asarray(target), rtol=1e-5, atol=1e-5)
