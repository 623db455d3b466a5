"""Optimiser from `config.optim`: AdamW (or Muon on the hidden matrices), warmup + cosine/polynomial
decay, clipping, decay mask."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from optax.contrib import MuonDimensionNumbers

# Parameters whose leaf name is one of these are never weight-decayed (norm scales, biases, the
# NormFormer per-head scales); kernels and embeddings are. Names, not ndim: scanned layers add a
# leading axis to every parameter.
NO_DECAY_NAMES = ("bias", "scale", "head_scale")


def hparams(c: ml_collections.ConfigDict, total_steps: int, warmup_of: int | None = None
            ) -> dict[str, np.ndarray]:
    """The schedule's numbers (`config.optim`'s rates, weight decays, warmup and end fractions, and the
    run's length) as float32 / int32 scalars. The trainer passes them into its jitted step as arrays, so the compiled
    step does not depend on them: a sweep over the rate or the length of a run reuses the programs of
    the persistent compilation cache instead of compiling every batch width again.

    `warmup_of`: the length whose warmup the run keeps (default `total_steps`). A run that a time
    budget shortens (train.time_budget_s) warms up over the steps of its planned length, and its
    warmup fraction is rescaled to the new one (the schedule rounds it back to those steps)."""
    frac = np.float32(c.warmup_frac)
    if warmup_of is not None and warmup_of != total_steps:
        frac = np.float32(max(1, round(float(c.warmup_frac) * warmup_of)) / total_steps)
    return {"lr": np.float32(c.lr), "muon_lr": np.float32(c.get("muon_lr", c.lr)),
            "weight_decay": np.float32(c.weight_decay),
            "warmup_frac": frac, "end_lr_frac": np.float32(c.end_lr_frac),
            "total_steps": np.int32(total_steps)}


def learning_rate_schedule(c: ml_collections.ConfigDict, total_steps: int, hp: dict[str, Any] | None = None
                           ) -> optax.Schedule:
    """Linear warmup over round(warmup_frac * total_steps) steps (at least 1), then `c.schedule` down to
    lr * end_lr_frac at total_steps: optax's linear_schedule joined with its cosine_decay_schedule /
    polynomial_schedule (power 1) / constant_schedule, written in jnp so that the numbers may be traced
    values (`hp`, from `hparams`; None: c's and total_steps as constants)."""
    if c.schedule not in ("cosine", "polynomial", "constant"):
        raise ValueError(f"unknown optim.schedule {c.schedule!r} (cosine | polynomial | constant)")
    hp = hparams(c, total_steps) if hp is None else hp
    lr, alpha = hp["lr"], hp["end_lr_frac"]
    warmup = jnp.maximum(1, jnp.round(hp["warmup_frac"] * hp["total_steps"]))
    decay_steps = jnp.maximum(1, hp["total_steps"] - warmup)

    def schedule(step):
        step = jnp.asarray(step, jnp.float32)
        t = jnp.clip(step - warmup, 0, decay_steps) / decay_steps  # 0 -> 1 over the decay
        if c.schedule == "cosine":
            decayed = lr * ((1 - alpha) * 0.5 * (1 + jnp.cos(jnp.pi * t)) + alpha)
        elif c.schedule == "polynomial":  # fairseq's polynomial_decay with power 1 (linear), as OFA/TiO
            decayed = (lr - lr * alpha) * (1 - t) + lr * alpha
        else:
            decayed = lr * jnp.ones_like(t)
        return jnp.where(step < warmup, lr * jnp.clip(step, 0, warmup) / warmup, decayed)

    return schedule


def decay_mask(params: Any) -> Any:
    def keep(path, _):
        return str(getattr(path[-1], "key", path[-1])) not in NO_DECAY_NAMES

    return jax.tree_util.tree_map_with_path(keep, params)


# Muon's matrices: how each hidden kernel maps inputs to outputs (its reduction and output axes),
# by the kernel's module name: (base ndim, reduction axes, output axes). Extra leading axes (the
# layer axis of scanned layers) are batch axes, orthogonalised one slice at a time.
_ATTN_IN = (3, (0,), (1, 2))  # query / key / value: [d_model, heads, head_dim]
_ATTN_OUT = (3, (0, 1), (2,))  # out: [heads, head_dim, d_model]
_DENSE = (2, (0,), (1,))
_CONV = (4, (0, 1, 2), (3,))  # HWIO
_MUON_MODULES = {"query": _ATTN_IN, "key": _ATTN_IN, "value": _ATTN_IN, "out": _ATTN_OUT}


def muon_dimension_numbers(params: Any) -> Any:
    """Per parameter, `MuonDimensionNumbers` for Muon's matrices or None for AdamW's.

    Muon gets the transformer layers' kernels (attention and FFN), the image projection and the
    ResNet's convolutions. AdamW keeps what is not a hidden matrix: embeddings (tokens, positions),
    the grounding heads' projections, norm scales and biases (as in Jordan et al.'s Muon, whose
    embeddings and output head stay on Adam)."""
    def spec(path, x):
        names = [str(getattr(k, "key", k)) for k in path]
        if names[-1] != "kernel" or len(names) < 2:
            return None
        module = names[-2]
        if names[0] == "resnet":
            base = _CONV
        elif any(n.startswith("layer_") or n == "layers" for n in names):
            base = _MUON_MODULES.get(module, _DENSE)
        elif module == "image_proj":
            base = _DENSE
        else:
            return None
        ndim, red, out = base
        extra = x.ndim - ndim
        if extra < 0:
            raise ValueError(f"muon: {'/'.join(names)} has shape {x.shape}, expected {ndim} axes or more")
        return MuonDimensionNumbers(reduction_axis=tuple(a + extra for a in red),
                                    output_axis=tuple(a + extra for a in out))

    return jax.tree_util.tree_map_with_path(spec, params)


def decoupled_weight_decay(schedule: optax.Schedule, weight_decay: Any, mask: Any
                           ) -> optax.GradientTransformation:
    """Adds -schedule(step) * weight_decay * param to the updates of the parameters `mask` (a tree of
    bools or a function of the params) selects: AdamW's decay, after an optimiser that has none."""
    def init(params):
        del params
        return optax.ScaleByScheduleState(count=jnp.zeros([], jnp.int32))

    def update(updates, state, params=None):
        if params is None:
            raise ValueError("decoupled_weight_decay needs the params")
        rate = schedule(state.count) * weight_decay
        keep = mask(params) if callable(mask) else mask
        updates = jax.tree.map(lambda u, p, k: u - rate * p if k else u, updates, params, keep)
        return updates, optax.ScaleByScheduleState(count=optax.safe_increment(state.count))

    return optax.GradientTransformation(init, update)


def make_optimizer(c: ml_collections.ConfigDict, total_steps: int, hp: dict[str, Any] | None = None
                   ) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """(optimizer, lr schedule). 'adam' and 'adamw' both use decoupled weight decay (as fairseq's
    Adam with --weight-decay, which OFA/TiO trained with). `hp` (`hparams`, maybe traced) gives the
    rates and the schedule's numbers; None takes c's. The optimiser state's structure does not depend
    on them.

    'muon': optax.contrib.muon (Nesterov momentum `muon_beta`, its update orthogonalised by
    Newton-Schulz) on the matrices of `muon_dimension_numbers`, at a peak rate of `muon_lr` on the same
    warmup and decay, without weight decay; AdamW at `lr` on the other parameters.
    The returned schedule is AdamW's (the one logged as `lr`)."""
    if c.name not in ("adam", "adamw", "muon"):
        raise ValueError(f"unknown optim.name {c.name!r} (adam | adamw | muon)")
    hp = hparams(c, total_steps) if hp is None else hp
    schedule = learning_rate_schedule(c, total_steps, hp)
    clip = optax.clip_by_global_norm(c.clip_norm) if c.clip_norm > 0 else optax.identity()
    if c.name == "muon":
        ratio = hp["muon_lr"] / hp["lr"]
        muon = optax.contrib.muon(
            lambda step: schedule(step) * ratio, ns_steps=int(c.get("muon_ns_steps", 5)), beta=c.muon_beta,
            weight_decay=0.0,
            weight_decay_mask=decay_mask, adam_learning_rate=schedule, adam_b1=c.b1, adam_b2=c.b2,
            eps=c.eps, adam_weight_decay=0.0, muon_weight_dimension_numbers=muon_dimension_numbers)
        # optax's Muon decays every parameter of its AdamW side; the decay mask applies here instead
        adam_decay = lambda params: jax.tree.map(  # noqa: E731
            lambda keep, dims: keep and dims is None, decay_mask(params), muon_dimension_numbers(params),
            is_leaf=lambda x: x is None or isinstance(x, MuonDimensionNumbers))
        return optax.chain(clip, muon, decoupled_weight_decay(schedule, hp["weight_decay"], adam_decay)), schedule
    tx = optax.chain(
        clip, optax.adamw(schedule, b1=c.b1, b2=c.b2, eps=c.eps, weight_decay=hp["weight_decay"], mask=decay_mask))
    return tx, schedule
