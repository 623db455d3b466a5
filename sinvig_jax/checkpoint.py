"""Checkpoints with orbax: train state, data-iterator state and the config, in the workdir.

Layout: `WORKDIR/checkpoints/<step>/{state,data,config,digests}` (keep-last-N) and
`WORKDIR/best/<step>/...` (the best by `config.train.best_metric`). Orbax writes each step into a
temporary directory and renames it when complete, so a run killed mid-save (even by SIGKILL) leaves
only a tmp directory that is never listed as a step; the previous checkpoint stays the latest.

Checksums: `digests` holds a crc32 of the host bytes of every array of the state (with its dtype and
shape) and of the canonical JSON of the data-iterator state and the config, saved in the same orbax
commit as the rest. `load_for_inference` and `Checkpointer.restore` / `saved_config` recompute them on
what they read and raise `CheckpointCorruptError` naming the step and the entry that differs, so a flipped
byte in an array file is an error instead of silently different (or NaN) weights. A checkpoint written
before the checksums loads with a warning. Any other failure to read a step (a truncated file, a missing
manifest, a truncated config JSON) is a `CheckpointCorruptError` naming the step directory too.
"""

from __future__ import annotations

import json
import logging
import os
import zlib
from collections.abc import Callable
from typing import Any

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp

from sinvig_jax.cli import UserError
from sinvig_jax.config_lib import drop_removed

log = logging.getLogger("sinvig_jax.checkpoint")

ITEMS = ("state", "data", "config", "digests")
DIGESTS = "digests"


class CheckpointNotFoundError(FileNotFoundError):
    pass


class CheckpointCorruptError(UserError):
    """A checkpoint step that cannot be read, or whose contents differ from the checksums saved with it."""


# -- checksums ---------------------------------------------------------------------------------------


def _key_name(k: Any) -> str:
    """One path entry as a plain name: a dict key, a namedtuple field or a sequence index alike, so that a
    tree saved with optax's namedtuples and one restored as dicts / lists give the same names."""
    for attr in ("key", "name", "idx"):
        if hasattr(k, attr):
            return str(getattr(k, attr))
    return str(k)


def _host_bytes(x: Any) -> np.ndarray | None:
    """The leaf's values as a flat uint8 numpy view, or None for an array this process cannot see whole.
    Several hosts would need each process to digest its addressable shards (keyed by shard index) and
    process 0 to gather them; one host sees every shard, which is all the trainer checks for now."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return None
    a = np.ascontiguousarray(np.asarray(x))
    return a.reshape(-1).view(np.uint8)


def array_digests(tree: Any) -> dict[str, list]:
    """{'a/b/c': [crc32, dtype, shape]} for every array leaf of `tree` (jax or numpy), from its host bytes."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    host = jax.device_get([x for _, x in leaves])  # one transfer for all leaves
    out = {}
    for (path, _), x in zip(leaves, host, strict=True):
        b = _host_bytes(x)
        if b is not None:
            out["/".join(_key_name(k) for k in path)] = [zlib.crc32(b), str(np.asarray(x).dtype),
                                                         list(np.shape(x))]
    return out


def json_digest(obj: Any) -> int:
    """crc32 of `obj`'s canonical JSON (as read back from JSON: string keys, lists; then sorted keys)."""
    return zlib.crc32(json.dumps(json.loads(json.dumps(obj)), sort_keys=True).encode())


def checkpoint_digests(state: Any, data_state: Any, config_json: Any) -> dict[str, Any]:
    """What `digests` holds for one checkpoint."""
    return {"format": "crc32", "state": array_digests(state), "data": json_digest(data_state),
            "config": json_digest(config_json)}


def verify(where: str, saved: dict[str, Any] | None, **items: Any) -> None:
    """Checks restored items (state=tree, data=JSON, config=JSON; any subset) against the `saved` digests
    of checkpoint `where`; CheckpointCorruptError names the first entry that differs. A checkpoint without
    digests (written before they were recorded) is only warned about."""
    if saved is None:
        log.warning("checkpoint %s has no checksums (written before they were recorded): not verified", where)
        return
    for name, value in items.items():
        if name != "state":
            if name in saved and json_digest(value) != saved[name]:
                raise CheckpointCorruptError(f"checkpoint {where}: its {name} item does not match the checksum "
                                             f"saved with it: the file is corrupt ({where}/{name})")
            continue
        want, got = saved.get("state", {}), array_digests(value)
        for key in sorted(set(want) & set(got)):
            if want[key] != got[key]:
                raise CheckpointCorruptError(
                    f"checkpoint {where}: array {key} does not match the checksum saved with it (crc32, dtype, "
                    f"shape {want[key]} saved, {got[key]} read): its file under {where}/state is corrupt; "
                    "restore an earlier step or a copy")
        asked = set(value) if isinstance(value, dict) else set()  # a restore may take some top-level entries
        missing = sorted(k for k in set(want) - set(got) if k.split("/", 1)[0] in asked)
        if missing:
            raise CheckpointCorruptError(f"checkpoint {where}: arrays {missing[:4]} saved with it are missing from "
                                         f"what was read ({where}/state)")


class _FailedReadFilter(logging.Filter):
    """Drops asyncio's "Task exception was never retrieved" reports: a failed orbax restore leaves one
    per array it was reading (hundreds of lines, each the same cause), and the error raised says it once."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Task exception was never retrieved")


def _quiet_failed_reads() -> None:
    logger = logging.getLogger("asyncio")
    if not any(isinstance(f, _FailedReadFilter) for f in logger.filters):
        logger.addFilter(_FailedReadFilter())


def _read(where: str, fn: Callable[[], Any]) -> Any:
    """fn() (an orbax restore of step `where`), any failure of it as CheckpointCorruptError naming the step."""
    try:
        return fn()
    except CheckpointCorruptError:
        raise
    except Exception as e:  # orbax, tensorstore and json each raise their own kinds for a damaged file
        _quiet_failed_reads()
        first = (str(e).strip().splitlines() or [""])[0][:300]
        raise CheckpointCorruptError(f"checkpoint {where} cannot be read ({type(e).__name__}: {first}): the "
                                     "step is damaged or incomplete; restore an earlier step or a copy") from e


def _saved_digests(mngr: ocp.CheckpointManager, step: int, where: str) -> dict[str, Any] | None:
    if not os.path.isdir(os.path.join(where, DIGESTS)):
        return None
    return dict(_read(where, lambda: mngr.restore(step, args=ocp.args.Composite(
        digests=ocp.args.JsonRestore()))).digests)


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
    return ocp.CheckpointManager(os.path.abspath(directory), options=options, item_names=ITEMS)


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
        config_json = json.loads(config.to_json_best_effort())
        # the checksums of what is saved, in the same commit (computed here, before the arrays may be donated)
        digests = checkpoint_digests(state, data_state, config_json)
        args = ocp.args.Composite(state=ocp.args.StandardSave(state),
                                  data=ocp.args.JsonSave(data_state),
                                  config=ocp.args.JsonSave(config_json),
                                  digests=ocp.args.JsonSave(digests))
        self.last.save(step, args=args, force=True)
        if self.best is not None and metrics and self.best_metric in metrics:
            self.best.save(step, args=args, metrics={k: float(v) for k, v in metrics.items()}, force=True)

    def step_dir(self, step: int) -> str:
        return os.path.join(str(self.last.directory), str(step))

    def saved_config(self, step: int, *, keep_removed: bool = False) -> dict[str, Any]:
        """The config saved with checkpoint `step` (as JSON: a nested dict), checked against its checksum,
        without the switches this version removed (`config_lib.drop_removed`) unless `keep_removed`."""
        where = self.step_dir(step)
        config = dict(_read(where, lambda: self.last.restore(
            step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))).config)
        saved = _saved_digests(self.last, step, where)
        if saved is not None:
            verify(where, saved, config=config)
        return config if keep_removed else drop_removed(config, where)

    def restore(self, step: int, abstract_state: Any) -> tuple[Any, Any]:
        """(state, data-iterator state) of checkpoint `step`, checked against their checksums."""
        where = self.step_dir(step)
        out = _read(where, lambda: self.last.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract_state), data=ocp.args.JsonRestore())))
        verify(where, _saved_digests(self.last, step, where), state=out.state, data=out.data)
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


WEIGHTS = ("auto", "raw")  # the callers' --weights: both serve the trained parameters


def load_for_inference(path: str, *, which: str = "latest", weights: str = "auto"
                       ) -> tuple[ml_collections.ConfigDict, Any, int]:
    """(config, params pytree of numpy arrays, step) from a workdir, for agents and evaluation.

    It serves the trained parameters, also of a checkpoint that holds a moving average of them (written
    with train.ema_decay > 0, which this version removed). weights: one of WEIGHTS."""
    if weights not in WEIGHTS:
        hint = " (the moving average of train.ema_decay, removed: checkpoints serve their trained parameters)"
        raise ValueError(f"weights must be one of {WEIGHTS}, got {weights!r}" + (hint if weights == "ema" else ""))
    root, step = resolve(path, which)
    where = os.path.join(root, str(step))
    mngr = _manager(root, max_to_keep=None, read_only=True)
    try:
        saved = _saved_digests(mngr, step, where)
        meta = dict(_read(where, lambda: mngr.restore(step, args=ocp.args.Composite(
            config=ocp.args.JsonRestore()))).config)
        if not isinstance(meta, dict) or not meta:
            raise CheckpointCorruptError(f"checkpoint {where}: its config is empty ({where}/config)")
        state = _read(where, lambda: mngr.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore()))).state
        verify(where, saved, state=state, config=meta)
    finally:
        mngr.close()
    config = ml_collections.ConfigDict(drop_removed(meta, where))
    if state.get("ema_params"):
        log.warning("checkpoint %s: serving its trained parameters; the moving average of them it also holds "
                    "(train.ema_decay) is not used", where)
    variables = {"params": state["params"]}
    if state.get("batch_stats"):
        variables["batch_stats"] = state["batch_stats"]
    return config, jax.tree.map(lambda x: x, variables), step
