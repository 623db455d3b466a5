"""train(): a resumed run continues the same loss curve as an uninterrupted one; checkpoints, metrics
files and the crash-safety of checkpoint directories."""

import functools
import json
import os

import jax
import numpy as np
import pytest

from sinvig_jax import checkpoint as ckpt_lib
from sinvig_jax import train, train_budget
from sinvig_jax.metric_writers import read_jsonl
from tests.conftest import persistent_compile_cache, tiny_train_config


def losses(workdir):
    return {r["step"]: r["loss"] for r in read_jsonl(os.path.join(workdir, "metrics.jsonl")) if "loss" in r}


@pytest.fixture(scope="module", autouse=True)
def compile_cache(tmp_path_factory):
    """The persistent compilation cache for this module's runs: every `train` call jits its own step
    function, so without it each run recompiles the same programs (one per batch shape)."""
    with persistent_compile_cache(str(tmp_path_factory.mktemp("jax_cache"))):
        yield


def full_and_resumed(cfg, tmp_path_factory):
    """Workdirs of 8 uninterrupted steps and of 4 steps, stopped, then resumed to 8; the first 4 losses."""
    full = str(tmp_path_factory.mktemp("full"))
    train.train(cfg, full)
    part = str(tmp_path_factory.mktemp("part"))
    train.train(cfg, part, stop_after=4)  # "killed" after the step-4 checkpoint
    first = losses(part)
    train.train(cfg, part)  # resumes from the workdir
    return cfg, full, part, first


@pytest.fixture(scope="module")
def runs(tiny_world, tmp_path_factory):
    """The module's one pair of runs, in configs/tabletop_tiny.py's shape: length-bucketed batches (windows
    of 3 batches, so the step-4 checkpoint is one batch into the second window) and the region heads
    (their targets through the pipeline). The other tests reuse its workdirs and compiled programs."""
    cfg = tiny_train_config(tiny_world, total_steps=8, log_every=1, ckpt_every=4, eval_every=0)
    cfg.data.update(length_buckets=(32, 48), dec_length_buckets=(8,), bucket_window=3)
    cfg.model.region_heads = True
    return full_and_resumed(cfg, tmp_path_factory)


def assert_resumed_exactly(runs):
    _, full, part, first = runs
    a, b = losses(full), losses(part)
    assert sorted(first) == [1, 2, 3, 4] and sorted(b) == list(range(1, 9))
    # Same batches (data-iterator state restored) and same dropout keys (folded from the step).
    np.testing.assert_allclose([b[s] for s in range(1, 9)], [a[s] for s in range(1, 9)], rtol=1e-5)


def test_resume_matches_uninterrupted(runs):
    assert_resumed_exactly(runs)
    _, full, part, _ = runs  # and the same parameters
    a, b = (ckpt_lib.load_for_inference(w)[1]["params"] for w in (full, part))
    jax.tree.map(functools.partial(np.testing.assert_allclose, rtol=1e-5, atol=1e-6), a, b)


def old_layout_copy(src: str, dst: str, ema_decay: float) -> None:
    """A copy of workdir `src`'s last checkpoint as a version with train.ema_decay wrote it: the config
    with the field, the state with an `ema_params` entry ({} when off; else the parameters halved, an
    average unlike them)."""
    import ml_collections
    import orbax.checkpoint as ocp

    root, step = ckpt_lib.resolve(src)
    mngr = ocp.CheckpointManager(root, options=ocp.CheckpointManagerOptions(read_only=True),
                                 item_names=ckpt_lib.ITEMS)
    got = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(), data=ocp.args.JsonRestore(),
                                                     config=ocp.args.JsonRestore()))
    mngr.close()
    state = dict(got.state, ema_params=jax.tree.map(lambda x: x / 2, got.state["params"]) if ema_decay else {})
    config = ml_collections.ConfigDict(dict(got.config))
    config.train.ema_decay = ema_decay
    ckpt = ckpt_lib.Checkpointer(dst, keep=1)
    ckpt.save(step, state, dict(got.data), config)
    ckpt.close()


def test_checkpoints_of_the_removed_moving_average_load_and_resume_or_refuse(runs, tmp_path, caplog):
    """Checkpoints written while train.ema_decay existed. With it off (an empty ema_params entry in the
    state) one loads for inference and resumes; with it on one serves its trained parameters, not the
    average (with a warning), and a resume is refused naming the field, with nothing written."""
    import logging

    cfg, full, _, _ = runs
    _, want, _ = ckpt_lib.load_for_inference(full)
    plain, averaged = str(tmp_path / "plain"), str(tmp_path / "averaged")
    old_layout_copy(full, plain, 0.0)
    old_layout_copy(full, averaged, 0.9)
    with caplog.at_level(logging.WARNING):
        for work in (plain, averaged):
            config, got, step = ckpt_lib.load_for_inference(work)
            assert step == 8 and "ema_decay" not in config.train
            jax.tree.map(np.testing.assert_array_equal, got, want)
    assert caplog.text.count("the moving average of them it also holds (train.ema_decay) is not used") == 1
    with pytest.raises(ValueError, match=r"weights must be one of \('auto', 'raw'\), got 'ema' \(the moving average"):
        ckpt_lib.load_for_inference(plain, weights="ema")

    longer = cfg.copy_and_resolve_references()
    longer.train.total_steps = 9
    train.train(longer, plain)  # resumes at step 8
    assert sorted(losses(plain)) == [9] and ckpt_lib.resolve(plain)[1] == 9
    before = sorted(os.listdir(os.path.join(averaged, "checkpoints")))
    with pytest.raises(ValueError, match=r"trained with train.ema_decay=0.9, a moving average of the parameters "
                                         r"that this version removed: its train state does not resume here"):
        train.train(longer, averaged)
    assert sorted(os.listdir(os.path.join(averaged, "checkpoints"))) == before


def test_resume_with_another_model_config_is_refused(runs):
    cfg, _, part, _ = runs
    other = cfg.copy_and_resolve_references()
    other.model.ffn_dim = cfg.model.ffn_dim * 2
    other.model.dropout = 0.25
    before = sorted(os.listdir(os.path.join(part, "checkpoints")))
    with pytest.raises(ValueError, match=r"another model \(model.dropout: 0.0 there, 0.25 now, model.ffn_dim: "
                                         rf"{cfg.model.ffn_dim} there, {2 * cfg.model.ffn_dim} now\)"):
        train.train(other, part)
    assert sorted(os.listdir(os.path.join(part, "checkpoints"))) == before  # nothing written or removed


def test_resume_with_another_optimiser_is_refused(runs):
    cfg, _, part, _ = runs
    assert cfg.optim.name == "muon"  # tabletop_tiny's
    other = cfg.copy_and_resolve_references()
    other.optim.name = "adamw"
    before = sorted(os.listdir(os.path.join(part, "checkpoints")))
    with pytest.raises(ValueError, match=r"trained with optim.name='muon', whose state does not fit "
                                         r"optim.name='adamw'; resume it with --config.optim.name=muon"):
        train.train(other, part)
    assert sorted(os.listdir(os.path.join(part, "checkpoints"))) == before


def test_bucketed_run_compiles_each_width_once_and_trains_the_region_heads(runs):
    _, full, _, _ = runs
    rows = read_jsonl(os.path.join(full, "metrics.jsonl"))
    assert all(r["train/region_word_loss"] > 0 for r in rows if "loss" in r)
    shapes = [r["compiled_shapes"] for r in rows if "compiled_shapes" in r]
    assert shapes[0] == 1 and shapes[-1] > 1  # several batch widths, each compiled once
    assert any("examples_per_s" in r for r in rows)


def test_budget_total_steps_fits_the_steps_evals_and_checkpoints_left():
    bts = train_budget.budget_total_steps
    kw = dict(max_steps=2400, eval_every=550, eval_s=20.0, ckpt_every=550, ckpt_s=5.0)
    # 100 s gone at step 25, 0.5 s a step, 1200 s in all: 1100 s for steps, evals and checkpoints.
    total = bts(25, 100.0, 1200.0, 0.5, **kw)
    # evals and checkpoints at 550, 1100, 1650 and at the end: 4 x 25 s
    assert total == 25 + int((1100.0 - 4 * 25.0) / 0.5) == 2025
    assert 100.0 + (total - 25) * 0.5 + 4 * 25.0 <= 1200.0 < 100.0 + (total + 1 - 25) * 0.5 + 4 * 25.0
    assert bts(25, 100.0, 1e9, 0.5, **kw) == 2400  # never beyond train.total_steps
    assert bts(25, 1300.0, 1200.0, 0.5, **kw) == 25  # over budget: end here
    # at step 600 (550 done), 700 s left: 1100, 1650 and the end, 3 x 25 s
    assert bts(600, 500.0, 1200.0, 0.5, **kw) == 600 + int((700.0 - 3 * 25.0) / 0.5) == 1850
    # an end on a multiple of eval_every has no extra final eval
    assert bts(0, 0.0, 550 * 1.0 + 25.0, 1.0, **kw) == 550
    assert bts(0, 0.0, 10.0, 1.0, max_steps=100) == 10  # no evals, no checkpoint cost
    with pytest.raises(ValueError, match="step_s must be > 0"):
        bts(0, 0.0, 10.0, 0.0, max_steps=100)


def test_time_budget_sets_the_run_length_and_a_resume_keeps_it(runs, tmp_path):
    cfg, full, _, _ = runs
    # A budget no run fits: the first log step with a timed step (step 2; step 1 compiles) ends the run,
    # with its checkpoint, the schedule ended there, and the length saved for a resume to keep.
    tight = cfg.copy_and_resolve_references()
    tight.train.time_budget_s = 1e-6
    work = str(tmp_path / "tight")
    final = train.train(tight, work)
    assert final["step"] == 2 and final["total_steps"] == 2
    rows = read_jsonl(os.path.join(work, "metrics.jsonl"))
    assert [r["total_steps"] for r in rows if "total_steps" in r] == [2]
    np.testing.assert_allclose(losses(work)[1], losses(full)[1], rtol=1e-6)
    assert ckpt_lib.Checkpointer(work).latest_step() == 2
    assert ckpt_lib.Checkpointer(work).saved_config(2)["train"]["total_steps"] == 2
    again = train.train(tight, work)  # resumed: the checkpoint's length, so nothing left to run
    assert again["step"] == 2 and again["total_steps"] == 2
    bad = cfg.copy_and_resolve_references()
    bad.train.time_budget_s = -1.0
    with pytest.raises(ValueError, match="train.time_budget_s must be >= 0"):
        train.train(bad, str(tmp_path / "bad"))
    assert not (tmp_path / "bad").exists()  # refused before anything is written


def test_shortened_schedule_keeps_its_warmup_and_ends_at_the_new_length():
    """What train() passes into the step when a budget shortens a run (optim.hparams' warmup_of): the
    warmup's steps are those of train.total_steps, the decay reaches the end rate at the new length."""
    from configs import common
    from sinvig_jax import optim

    c = common.base_config().optim
    c.warmup_frac, c.lr, c.end_lr_frac = 0.03, 1e-3, 0.0
    hp = optim.hparams(c, 1500, warmup_of=2400)  # 72 warmup steps, as of 2400
    sched = optim.learning_rate_schedule(c, 1500, hp)
    assert float(sched(36)) == pytest.approx(0.5e-3)
    assert float(sched(72)) == pytest.approx(1e-3)
    assert float(sched(1500)) == pytest.approx(0.0, abs=1e-9)


def test_checkpoint_contents(runs):
    cfg, full, _, _ = runs
    root, step = ckpt_lib.resolve(full)
    assert step == 8
    config, variables, s = ckpt_lib.load_for_inference(full)
    assert s == 8 and config.model.d_model == cfg.model.d_model
    assert "token_embed" in variables["params"]
    assert os.path.isdir(os.path.join(full, "tensorboard")) and os.listdir(os.path.join(full, "tensorboard"))
    rows = read_jsonl(os.path.join(full, "metrics.jsonl"))
    keys = set().union(*rows)
    assert {"loss", "accuracy", "lr", "grad_norm", "examples_per_s", "step_time_s", "compile_s"} <= keys


def test_unfinished_checkpoint_is_ignored(runs, tmp_path):
    """A save killed midway leaves orbax's tmp directory, which never counts as a step."""
    import shutil

    _, full, _, _ = runs
    work = tmp_path / "w"
    shutil.copytree(full, work)
    ck = work / "checkpoints"
    # Simulate a crash while writing step 12: a partially written tmp dir next to the good steps.
    partial = ck / "12.orbax-checkpoint-tmp-1234"
    shutil.copytree(ck / "8", partial)
    (partial / "state" / "garbage").write_text("half-written")
    assert ckpt_lib.resolve(str(work))[1] == 8
    assert train.ckpt_lib.Checkpointer(str(work)).latest_step() == 8


def test_missing_checkpoint_error(tmp_path):
    with pytest.raises(ckpt_lib.CheckpointNotFoundError, match="no checkpoint"):
        ckpt_lib.load_for_inference(str(tmp_path))


def test_cli_stop_after_must_be_a_step(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:  # refused before any config, data or model is touched
        train.main(["--config", "configs/tabletop_tiny.py", "--workdir", str(tmp_path / "w"), "--stop_after", "0"])
    assert e.value.code == 2 and "--stop_after must be a step >= 1, got 0" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()


def test_config_saved_with_checkpoint(runs):
    _, full, _, _ = runs
    root, step = ckpt_lib.resolve(full)
    cfg_dir = os.path.join(root, str(step), "config")
    files = os.listdir(cfg_dir)
    blob = json.load(open(os.path.join(cfg_dir, files[0])))
    assert blob["model"]["d_model"] == 32


def test_nonfinite_loss_stops_run_with_checkpoint_intact(runs, tmp_path):
    import shutil

    cfg, full, _, _ = runs
    work = tmp_path / "nan"
    shutil.copytree(full, work)  # a good checkpoint at step 8
    cfg = cfg.copy_and_resolve_references()
    cfg.train.total_steps = 12
    cfg.optim.lr = 1e30  # diverges at once
    cfg.optim.clip_norm = 0.0
    with pytest.raises(train.NonFiniteLossError, match="non-finite loss"):
        train.train(cfg, str(work))
    # the run stopped before saving anything non-finite: the latest checkpoint is the good one or a
    # later one whose params are still finite
    _, variables, step = ckpt_lib.load_for_inference(str(work))
    assert all(np.isfinite(np.asarray(x)).all() for x in __import__("jax").tree.leaves(variables))


def test_init_from_loads_params_and_starts_the_optimiser_fresh(runs, tmp_path):
    import jax

    from sinvig_jax import optim
    from sinvig_jax.models import build_model

    cfg, full, _, _ = runs
    _, source, step = ckpt_lib.load_for_inference(full)
    assert step == 8
    # A run started from the 8-step checkpoint: its first loss is the source model's, not a fresh init's.
    warm = str(tmp_path / "warm")
    cfg2 = cfg.copy_and_resolve_references()
    cfg2.train.update(total_steps=2, ckpt_every=2, init_from=full)
    train.train(cfg2, warm)
    assert losses(warm)[1] < losses(full)[1] - 0.1
    _, after, step2 = ckpt_lib.load_for_inference(warm)
    assert step2 == 2  # the step counts from 0 again
    # warm_start itself: exactly the checkpoint's params, the optimiser state as initialised.
    model = build_model(cfg.model)
    tx, _ = optim.make_optimizer(cfg.optim, 8)
    state = train.init_state(model, tx, cfg, jax.random.key(1))
    shardings = jax.tree.map(lambda x: x.sharding, state)
    warmed = train.warm_start(state, full, shardings)
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(warmed.params), source["params"])
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(warmed.opt_state), jax.device_get(state.opt_state))
    # Another model shape: a clear error naming the parameter.
    other = cfg.copy_and_resolve_references()
    other.model.ffn_dim = cfg.model.ffn_dim * 2
    model2 = build_model(other.model)
    state2 = train.init_state(model2, tx, other, jax.random.key(1))
    with pytest.raises(ValueError, match=r"train.init_from=.*do not fit this model.*other shapes.*ffn"):
        train.warm_start(state2, full, jax.tree.map(lambda x: x.sharding, state2))
