"""`python -m sinvig_jax.summary --mesh`: training memory per device from shapes, against the trainer's own
shardings and (slow) XLA's memory analysis of the compiled train step on 8 fake CPU devices."""

import jax
import ml_collections
import numpy as np
import pytest

from configs import sinvig_huge
from sinvig_jax import optim, summary
from sinvig_jax import train as train_lib
from sinvig_jax.models.encdec import fill_shape_only_markers
from tests.conftest import tiny_model_config


def _config(optimizer="adam", **model):
    """configs/sinvig_huge.py's training options (Adam, remat, scan, bf16) on the tiny model."""
    c = sinvig_huge.get_config()
    c.model = tiny_model_config(remat=True, scan=True, dtype="bfloat16", enc_layers=2, dec_layers=2, dropout=0.1,
                                **model)
    fill_shape_only_markers(c.model)
    c.optim.name = optimizer
    c.data.batch_size = 16
    return c


def test_parse_mesh():
    assert summary.parse_mesh("data=2,fsdp=4") == {"data": 2, "fsdp": 4}
    assert summary.parse_mesh("fsdp=8") == {"data": 1, "fsdp": 8}
    for bad in ("data=0", "model=2", "data=x", "fsdp"):
        with pytest.raises(ValueError, match="data=D,fsdp=F"):
            summary.parse_mesh(bad)


def test_state_bytes_are_the_trainers_shards_and_activations_follow_remat_and_batch():
    c = _config()
    est = summary.training_memory(c, {"data": 2, "fsdp": 4})
    # the state's bytes per device are those of the shards the trainer's shardings give (8 fake devices)
    mesh = train_lib.make_mesh(ml_collections.ConfigDict({"data": 2, "fsdp": 4}))
    model = summary.build_model(c.model)
    tx, _ = optim.make_optimizer(c.optim, 1000)
    state = jax.eval_shape(lambda r: train_lib.init_state(model, tx, c, r), jax.random.key(0))
    shardings = train_lib.state_shardings(state, mesh)

    def shard_bytes(tree, sh):
        return sum(int(np.prod(s.shard_shape(x.shape))) * x.dtype.itemsize
                   for x, s in zip(jax.tree.leaves(tree), jax.tree.leaves(sh), strict=True))

    assert est["params"] == shard_bytes(state.params, shardings.params)
    assert est["optimizer_state"] == shard_bytes(state.opt_state, shardings.opt_state)
    assert 2 * est["params"] <= est["optimizer_state"] < 2 * est["params"] + 1024  # Adam: two moments + a count
    full = summary.training_memory(c, {"data": 8, "fsdp": 1})
    # (at this size most leaves are below the sharding rule's minimum and stay whole)
    assert full["params"] / 4 <= est["params"] < full["params"]
    assert full["activations_remat"] == est["activations_remat"]
    # remat keeps less than it recomputes; the saved activations grow with the batch
    assert est["activations_remat"] < est["activations_no_remat"] and est["total_remat"] < est["total_no_remat"]
    double = summary.saved_activation_bytes(c.model, 4, c.model.max_enc_text_len, c.model.max_dec_len, remat=True)
    assert 1.8 < double / est["activations_remat"] <= 2.0  # 2 -> 4 examples; a few batch-free residuals
    # Muon keeps one momentum on its matrices (and Adam's two moments on the rest): less than Adam
    m = _config("muon")
    muon_tx, _ = optim.make_optimizer(m.optim, 1000)
    muon_state = summary.sharded_bytes(jax.eval_shape(muon_tx.init, state.params), 4)
    assert est["params"] < muon_state < est["optimizer_state"]
    # a device between the two totals: the sharded run fits it, the replicated one does not
    gb = (est["total_remat"] + full["total_remat"]) / 2 / 1e9
    table = summary.memory_table([est, full], device_gb=gb)
    fits = next(line for line in table.splitlines() if "with remat" in line and " GB" in line)
    assert "data=2,fsdp=4" in table and fits.split()[-4:] == ["fits", "does", "not", "fit"]


@pytest.mark.slow
def test_the_estimate_is_close_to_xlas_memory_analysis_of_the_compiled_step():
    """The compiled train step's argument bytes are the estimate's state to the byte; its peak (arguments +
    temporaries) within 35% of the estimate's total (tiny shapes, where no one buffer dominates; the
    medium model's peak came out 2.5% apart, docs/PAPER_SCALE.md)."""
    c = _config()
    mesh = {"data": 2, "fsdp": 4}
    est = summary.training_memory(c, mesh)
    got = summary.compiled_memory(c, mesh)
    state = est["params"] + est["optimizer_state"] + est["batch"]
    assert abs(got["arguments"] - state) <= 64
    assert 0.65 < est["total"] / got["peak"] < 1.35
