"""Checkpoints with orbax: train state, data-iterator state and the config, in the workdir.

Layout: `WORKDIR/checkpoints/<step>/{state,data,config}` (keep-last-N) and
`WORKDIR/best/<step>/...` (the best by `config.train.best_metric`). Orbax writes each step into a
temporary directory and renames it when complete, so a run killed mid-save (even by SIGKILL) leaves
only a tmp directory that is never listed as a step; the previous checkpoint stays the latest.
"""

from __future__ import annotations

import json
import logging
import os
from typing import Any

import jax
import ml_collections
import orbax.checkpoint as ocp

log = logging.getLogger("sinvig_jax.checkpoint")


class CheckpointNotFoundError(FileNotFoundError):
    pass


def _manager(directory: str, *, max_to_keep: int | None, best_metric: str | None = None,
             read_only: bool = False) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep,
        best_fn=(lambda m: m[best_metric]) if best_metric else None,
        best_mode="max",
        cleanup_tmp_directories=not read_only,
        create=not read_only,
        read_only=read_only,
    )
    return ocp.CheckpointManager(os.path.abspath(directory), options=options,
                                 item_names=("state", "data", "config"))


class Checkpointer:
    """Last-N checkpoints plus the best one, for one workdir."""

    def __init__(self, workdir: str, *, keep: int = 3, best_metric: str | None = None):
        self.last = _manager(os.path.join(workdir, "checkpoints"), max_to_keep=keep)
        self.best_metric = best_metric
        self.best = _manager(os.path.join(workdir, "best"), max_to_keep=1, best_metric=best_metric) \
            if best_metric else None

    def latest_step(self) -> int | None:
        return self.last.latest_step()

    def save(self, step: int, state: Any, data_state: Any, config: ml_collections.ConfigDict,
             metrics: dict[str, float] | None = None) -> None:
        args = ocp.args.Composite(state=ocp.args.StandardSave(state),
                                  data=ocp.args.JsonSave(data_state),
                                  config=ocp.args.JsonSave(json.loads(config.to_json_best_effort())))
        self.last.save(step, args=args, force=True)
        if self.best is not None and metrics and self.best_metric in metrics:
            self.best.save(step, args=args, metrics={k: float(v) for k, v in metrics.items()}, force=True)

    def saved_config(self, step: int) -> dict[str, Any]:
        """The config saved with checkpoint `step` (as JSON: a nested dict)."""
        return dict(self.last.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore())).config)

    def restore(self, step: int, abstract_state: Any) -> tuple[Any, Any]:
        out = self.last.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract_state), data=ocp.args.JsonRestore()))
        return out.state, out.data

    def wait(self) -> None:
        self.last.wait_until_finished()
        if self.best is not None:
            self.best.wait_until_finished()

    def close(self) -> None:
        self.wait()
        self.last.close()
        if self.best is not None:
            self.best.close()


def resolve(path: str, which: str = "latest") -> tuple[str, int]:
    """A workdir (or its checkpoints/ or best/ dir) -> (checkpoint root, step). which: latest | best."""
    path = os.path.abspath(path)
    for root in (os.path.join(path, "best" if which == "best" else "checkpoints"), path):
        if os.path.isdir(root):
            steps = sorted(int(d) for d in os.listdir(root) if d.isdigit()
                           and os.path.isdir(os.path.join(root, d, "state")))
            if steps:
                return root, steps[-1]
    raise CheckpointNotFoundError(f"no checkpoint under {path!r} (expected {path}/checkpoints/<step>/state)")


WEIGHTS = ("auto", "ema", "raw")


def load_for_inference(path: str, *, which: str = "latest", weights: str = "auto"
                       ) -> tuple[ml_collections.ConfigDict, Any, int]:
    """(config, params pytree of numpy arrays, step) from a workdir, for agents and evaluation.

    weights: 'auto' serves the moving average of the parameters where the run kept one
    (train.ema_decay > 0), else the trained ones; 'ema' insists on the average; 'raw' takes the trained
    parameters themselves."""
    if weights not in WEIGHTS:
        raise ValueError(f"weights must be one of {WEIGHTS}, got {weights!r}")
    root, step = resolve(path, which)
    mngr = _manager(root, max_to_keep=None, read_only=True)
    meta = mngr.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))
    config = ml_collections.ConfigDict(meta.config)
    restored = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))
    state = restored.state
    mngr.close()
    ema = state.get("ema_params")
    if weights == "ema" and not ema:
        raise ValueError(f"checkpoint {root}/{step} holds no moving average of its parameters (trained with "
                         "train.ema_decay=0): load it with weights='raw' or 'auto'")
    served = "ema" if ema and weights != "raw" else "raw"
    log.info("loaded %s/%d: the %s parameters", root, step, "moving average of the" if served == "ema" else "trained")
    variables = {"params": ema if served == "ema" else state["params"]}
    if state.get("batch_stats"):
        variables["batch_stats"] = state["batch_stats"]
    return config, jax.tree.map(lambda x: x, variables), step
