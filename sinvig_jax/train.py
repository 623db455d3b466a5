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
from sinvig_jax import cli, config_lib, losses, optim, setup_cli_logging
from sinvig_jax.compile_cache import enable_compile_cache
from sinvig_jax.input_pipeline import REGION_KEYS, RELATION_KEYS, TASKS  # task_id in batches indexes TASKS
from sinvig_jax.loading import resolve_turn_markers
from sinvig_jax.metric_writers import MetricWriter
from sinvig_jax.models import build_model
from sinvig_jax.models.sharding import param_partition_specs
from sinvig_jax.prompts import Task
from sinvig_jax.train_budget import BUDGET_CKPT_GUESS_S, BUDGET_EVAL_GUESS_S, budget_total_steps, process0_value
from sinvig_jax.train_eval import evaluate_val, make_eval_step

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

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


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
    # the loss: the token loss plus the weighted region heads' terms (`loss_terms`); the weights are
    # constants of the step unless `hp` brings them (losses.loss_hparams)
    const_weights = losses.loss_hparams(config)

    def train_step(state: TrainState, batch: dict[str, jax.Array], hp: dict[str, jax.Array] | None = None
                   ) -> tuple[TrainState, dict[str, jax.Array]]:
        # hp (optim.hparams as arrays, and losses.loss_hparams if the caller adds them): the rates, the schedule's
        # numbers and the loss weights as inputs of the compiled step, not constants in it (one program
        # for a sweep's arms); None: those of `tx` / `schedule` / the config.
        tx_, schedule_ = (tx, schedule) if hp is None else optim.make_optimizer(config.optim, 0, hp)
        lw = hp if hp is not None and "loss_word" in hp else const_weights
        term_weights = {"token": 1.0, **{t: lw[f"loss_{t}"] for t in losses.LOSS_TERM_WEIGHTS}}

        rng = jax.random.fold_in(jax.random.key(seed + 1), state.step)
        weights = (batch["dec_targets"] > 0).astype(jnp.float32)
        cells, region_words, region_bins, dropped = (losses.region_cell_targets(batch, region_cells) if regions
                                                     else (None, None, None, None))
        relations = losses.relation_cell_targets(batch, cells) if rel_head else None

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
            terms, tok_loss, correct, aux = losses.loss_terms(
                outputs, batch, region_words, region_bins, label_smoothing=label_smoothing, bin_sigma=bin_sigma,
                regions=regions, cand_head=cand_head, relations=relations)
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
        # One conditional picks the whole new or old state. A `where` per leaf instead lets XLA copy the
        # scalar chain that computes `ok` (and the schedule's rate) into every leaf's fusion: for the
        # tabletop model 5x the HLO and 2.5x the compile time, at the same step time (BENCHMARKS.md).
        params, opt, stats = jax.lax.cond(ok, lambda: (new_params, new_opt, new_stats),
                                          lambda: (state.params, state.opt_state, state.batch_stats))
        new_state = TrainState(step=state.step + 1, params=params, opt_state=opt, batch_stats=stats,
                               nonfinite=state.nonfinite + (~ok).astype(jnp.int32))
        loss_k, w_k = losses.task_sums(tok_loss, weights, batch["task_id"])
        corr_k, _ = losses.task_sums(correct, weights, batch["task_id"])
        metrics = {"loss": loss, "accuracy": correct.sum() / jnp.maximum(weights.sum(), 1.0),
                   "grad_norm": grad_norm, "lr": schedule_(state.step),
                   "task_loss": loss_k, "task_correct": corr_k, "task_tokens": w_k,
                   **{f"region_{k}": v for k, v in aux.items()},
                   **({"region_cells_dropped": dropped} if dropped is not None else {})}
        return new_state, metrics

    return train_step


def init_state(model, tx, config: ml_collections.ConfigDict, rng: jax.Array) -> TrainState:
    from sinvig_jax.models.encdec import init_variables

    del config  # the state's layout follows from the model and the optimiser alone
    variables = init_variables(model, rng)
    params = variables["params"]
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params),
                      batch_stats=variables.get("batch_stats", {}), nonfinite=jnp.zeros((), jnp.int32))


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
    return dataclasses.replace(state, params=loaded["params"], batch_stats=loaded["batch_stats"])


def state_shardings(abstract_state: TrainState, mesh) -> TrainState:
    """Params and optimiser moments sharded over `fsdp` by shape; scalars replicated."""
    specs = param_partition_specs(abstract_state, mesh, axis_name="fsdp")
    return jax.tree.map(lambda s: NamedSharding(mesh, s), specs)


# --------------------------------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------------------------------
def check_resumable(saved: dict[str, Any], config: ml_collections.ConfigDict, workdir: str, step: int) -> None:
    """Raises ValueError when the workdir's checkpoint was trained with another model config.

    `saved` is the checkpoint's config as saved (`Checkpointer.saved_config(step, keep_removed=True)`).
    Resuming restores the parameters into this config's model, so a changed `model` field (a width,
    a head, the image size) would either fail deep inside the checkpoint library or, for fields that
    leave the shapes alone, silently continue a different model. Fields present in only one of the
    two (a config from an older version) are not compared; a removed model switch that was on is refused
    (`config_lib.drop_removed`). Nor is another optimiser (`optim.name`): its state has another
    structure, nor a state with a moving average of the parameters (`train.ema_decay` > 0, removed).
    Other sections (steps, data, the optimiser's settings) may change between runs, e.g. a longer
    schedule; the data's files may not (`TrainIterator.set_state` refuses a saved position on other
    files)."""
    name_then, name_now = saved.get("optim", {}).get("name"), config.optim.get("name")
    if name_then is not None and name_then != name_now:
        raise ValueError(f"workdir {workdir!r} holds a checkpoint (step {step}) trained with optim.name="
                         f"{name_then!r}, whose state does not fit optim.name={name_now!r}; resume it with "
                         f"--config.optim.name={name_then} or start a new --workdir (train.init_from= starts "
                         f"from its weights with a fresh optimiser)")
    ema = float(saved.get("train", {}).get("ema_decay", 0.0) or 0.0)
    if ema:
        raise ValueError(f"workdir {workdir!r} holds a checkpoint (step {step}) trained with train.ema_decay={ema}, "
                         "a moving average of the parameters that this version removed: its train state does not "
                         "resume here. Start a new --workdir (train.init_from= starts from its trained weights) or "
                         "resume it with the version that trained it")
    saved = config_lib.drop_removed(saved, f"workdir {workdir!r}, checkpoint step {step}")
    now = json.loads(config.model.to_json_best_effort())
    before = saved.get("model", {})
    diff = {k: (before[k], now[k]) for k in sorted(set(before) & set(now)) if before[k] != now[k]}
    if diff:
        fields = ", ".join(f"model.{k}: {a!r} there, {b!r} now" for k, (a, b) in diff.items())
        raise ValueError(f"workdir {workdir!r} holds a checkpoint (step {step}) of another model ({fields}); "
                         f"resume it with its own config or start a new --workdir (train.init_from= starts "
                         f"from its weights where the shapes fit)")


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
        saved = ckpt.saved_config(start, keep_removed=True)  # as saved: train.ema_decay tells the state's entries
        check_resumable(saved, config, workdir, start)
        if budget:
            total_steps = min(max_steps, int(saved.get("train", {}).get("total_steps", max_steps)))
            budget_fixed = True
            log.info("time budget: resuming with the checkpoint's run length, %d steps", total_steps)
        abstract_sharded = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
                                        abstract, shardings)
        target = abstract_sharded.as_dict()
        if "ema_decay" in saved.get("train", {}):  # written with train.ema_decay=0: an empty ema_params entry
            target["ema_params"] = {}  # (check_resumable refused one with the average on)
        restored, data_state = ckpt.restore(start, target)
        restored.pop("ema_params", None)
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
    step_inputs = losses.loss_hparams(config)  # the loss weights: inputs of the step beside optim.hparams

    def run_hparams(total: int) -> dict[str, jax.Array]:
        """optim.hparams for a run of `total` steps (the warmup of train.total_steps) and the loss weights, as
        replicated arrays: the compiled step takes them as inputs, so a length a time budget sets, or another
        rate or weight, compiles nothing."""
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
        """val/* of the trained weights."""
        stats = {"batch_stats": state.batch_stats} if state.batch_stats else {}
        return evaluate_val({"params": state.params, **stats}, eval_step, grounder, val_batches, tok_batches)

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
                row.update(losses.region_log_row(m))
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
