"""What every evaluator shares: roles loaded from checkpoints, the evaluated records, fixed-shape batches.

A `Role` is one checkpoint loaded for inference (config, weights, tokenizer, jitted `RoleModel`).
Checkpoints with the same model definition share one `RoleModel` (`agent.shared_role_model`, also
used by the self-play engine's agents), so each jitted call compiles once per shape however many
checkpoints are mixed (cross-validation); weights are passed per call.

Every model call goes through `run_batched`: rows are cut into batches of a fixed size, the last one
padded by repeating its last row (results of padding rows are dropped), and token arrays are padded
to the role's fixed encoder / decoder lengths, so a jitted function sees one shape per role.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Callable, Sequence
from typing import Any

import ml_collections
import numpy as np

from data_pipelines import records as rec_lib
from sinvig_jax import prompts
from sinvig_jax import tokenizer as tk
from sinvig_jax.images import preprocess_image
from sinvig_jax.prompts import Task

log = logging.getLogger(__name__)

ROLE_NAMES = ("questioner", "guesser", "oracle")


@dataclasses.dataclass(eq=False)
class Role:
    """One checkpoint loaded for inference. `model` holds the jitted calls; `variables` the weights."""

    name: str  # display name (the workdir's base name unless given)
    path: str  # as given (relative paths stay relative: results files carry no machine paths)
    config: ml_collections.ConfigDict
    variables: Any
    step: int
    tokenizer: tk.Tokenizer
    model: Any  # sinvig_jax.inference.RoleModel

    @property
    def image_size(self) -> int:
        return int(self.config.model.image_size)

    @property
    def max_enc(self) -> int:
        return int(self.config.model.max_enc_text_len)

    @property
    def max_dec(self) -> int:
        return int(self.config.model.max_dec_len)

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "path": self.path, "step": self.step,
                "model": str(self.config.model.get("variant", ""))}

    # -- prompts (built only through sinvig_jax.prompts) -------------------------------------------
    def encode(self, task: Task, **prompt_kw) -> np.ndarray:
        """Unpadded encoder ids of `task`'s prompt for this role's tokenizer and length."""
        return prompts.encode_prompt(self.tokenizer, prompts.build_prompt(task, **prompt_kw), self.max_enc)

    def decoder_pair(self, task: Task, target) -> tuple[np.ndarray, np.ndarray]:
        """(dec_inputs, dec_targets), padded to max_dec, of `<s> target </s>` (teacher forcing)."""
        dec = prompts.encode_target(self.tokenizer, task, target, self.max_dec)
        return pad_to(dec[:-1], self.max_dec), pad_to(dec[1:], self.max_dec)


def _role_model(config: ml_collections.ConfigDict, tok: tk.Tokenizer):
    # The agent's cache: evaluators and the self-play engine's agents share compiled functions.
    from sinvig_jax.agent import shared_role_model

    return shared_role_model(config.model, tok)


_LOADED: dict[tuple[str, str, str], Role] = {}


def load_role(path: str, *, name: str | None = None, tokenizer_path: str | None = None,
              data_dir: str | None = None, which: str = "latest", weights: str = "auto") -> Role:
    """A checkpoint workdir -> Role (each workdir is restored once per process), by the loader the agent
    and self-play use (`sinvig_jax.loading.load`: config, weights and tokenizer by one rule). `weights`:
    checkpoint.load_for_inference's (the moving average of the parameters where the run kept one)."""
    from sinvig_jax import loading

    key = (os.path.abspath(path), which, weights)
    if key not in _LOADED:
        import jax
        import jax.numpy as jnp

        loaded = loading.load(path, tokenizer_path=tokenizer_path, data_dir=data_dir, which=which, weights=weights)
        variables = jax.tree.map(jnp.asarray, loaded.variables)  # on the device once, not per call
        _LOADED[key] = Role(name=name or os.path.basename(os.path.normpath(path)), path=os.path.normpath(path),
                            config=loaded.config, variables=variables, step=loaded.step, tokenizer=loaded.tokenizer,
                            model=_role_model(loaded.config, loaded.tokenizer))
    role = _LOADED[key]
    if name and name != role.name:
        role = dataclasses.replace(role, name=name)
    return role


@dataclasses.dataclass(frozen=True)
class RoleAssignment:
    """Which checkpoint plays each role (the paper's cross-validation mixes them)."""

    questioner: Role
    guesser: Role
    oracle: Role

    def label(self) -> str:
        names = {r.name for r in (self.questioner, self.guesser, self.oracle)}
        if len(names) == 1:
            return self.questioner.name
        return f"Q={self.questioner.name} G={self.guesser.name} O={self.oracle.name}"

    def describe(self) -> dict[str, Any]:
        return {r: getattr(self, r).describe() for r in ROLE_NAMES}


# --------------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------------
class EvalData:
    """The labeled, valid records of one split (file order), with preprocessed images per size."""

    def __init__(self, records: Sequence[rec_lib.Record], *, split: str, path: str = "", skipped: int = 0):
        self.records = list(records)
        self.split, self.path, self.skipped = split, path, skipped
        self._images: dict[int, np.ndarray] = {}

    @classmethod
    def load(cls, data_dir: str, split: str, max_examples: int | None = None) -> EvalData:
        path = os.path.join(data_dir, f"{split}.arrayrecord")
        out, skipped = [], 0
        reader = rec_lib.RecordReader(path)
        try:
            for i in range(len(reader)):
                if max_examples is not None and len(out) >= max_examples:
                    break
                try:
                    r = reader[i]
                    if r.target < 0:
                        raise rec_lib.InvalidRecordError(f"record {r.name}: unlabeled")
                    r.validate(require_dialogue=True)
                    tk.box_to_bins(r.target_box, r.width, r.height)
                except (rec_lib.InvalidRecordError, tk.BoxError) as e:
                    skipped += 1
                    log.warning("%s: skipping record %d: %s", path, i, e)
                    continue
                out.append(r)
        finally:
            reader.close()
        if not out:
            raise ValueError(f"{path}: no labeled, valid records to evaluate")
        return cls(out, split=split, path=path, skipped=skipped)

    def __len__(self) -> int:
        return len(self.records)

    def images(self, size: int) -> np.ndarray:
        """float32 [N, size, size, 3] of every record (computed once per size)."""
        if size not in self._images:
            self._images[size] = np.stack([preprocess_image(r.image, size) for r in self.records])
        return self._images[size]

    def target_bins(self, i: int) -> np.ndarray:
        r = self.records[i]
        return tk.box_to_bins(r.target_box, r.width, r.height)

    def image_sizes(self) -> np.ndarray:
        return np.asarray([[r.width, r.height] for r in self.records], np.int32)

    def target_boxes(self) -> np.ndarray:
        return np.stack([np.asarray(r.target_box, np.float32) for r in self.records])


# --------------------------------------------------------------------------------------------------
# Batching
# --------------------------------------------------------------------------------------------------
def pad_to(ids: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros(n, np.int32)
    ids = np.asarray(ids, np.int32)[:n]
    out[: len(ids)] = ids
    return out


def run_batched(fn: Callable[..., Any], n: int, batch_size: int, make_batch: Callable[[np.ndarray], tuple],
                *, progress=None) -> list[np.ndarray]:
    """Calls `fn(*make_batch(rows))` over fixed-size batches of rows 0..n-1; returns each output
    (a tuple of arrays, or one array) concatenated over the n real rows, as numpy.

    The last batch repeats its last row up to `batch_size`, so `fn` sees a single shape.
    `progress` (a tqdm bar) is advanced by the number of real rows.
    """
    outs: list[list[np.ndarray]] = []
    for start in range(0, n, batch_size):
        rows = np.arange(start, min(start + batch_size, n))
        real = len(rows)
        rows = np.concatenate([rows, np.full(batch_size - real, rows[-1])])
        res = fn(*make_batch(rows))
        res = res if isinstance(res, tuple) else (res,)
        res = [np.asarray(r)[:real] for r in res]
        if not outs:
            outs = [[] for _ in res]
        for acc, r in zip(outs, res, strict=True):
            acc.append(r)
        if progress is not None:
            progress.update(real)
    return [np.concatenate(acc) for acc in outs] if outs else []


def generate(role: Role, images: np.ndarray, enc: Sequence[np.ndarray], image_index: np.ndarray, *,
             kind: str, beam_size: int, max_len: int | None, batch_size: int, progress=None) -> np.ndarray:
    """Batched constrained generation: tokens [N, L] (EOS-terminated) for N prompts. Boxes: pass
    max_len=None (generate fixes their length; the same static arguments as the agent's calls)."""
    enc_arr = np.stack([pad_to(e, role.max_enc) for e in enc]) if len(enc) else np.zeros((0, role.max_enc), np.int32)

    opts = {"kind": kind, "beam_size": beam_size} | ({} if max_len is None else {"max_len": max_len})

    def call(img, toks):
        return role.model.generate(role.variables, img, toks, **opts)[0]

    out = run_batched(call, len(enc), batch_size, lambda rows: (images[image_index[rows]], enc_arr[rows]),
                      progress=progress)
    return out[0] if out else np.zeros((0, max_len or 5), np.int32)


def text_max_len(role: Role, override: int | None = None) -> int:
    """Output length of text generation: the override or config.decode.max_question_len, within the
    decoder's positions (BOS takes one)."""
    want = override or int(role.config.get("decode", {}).get("max_question_len", role.max_dec - 1))
    return max(2, min(want, role.max_dec - 1))


def decode_text(role: Role, tokens: np.ndarray) -> list[str]:
    return [role.tokenizer.decode([int(t) for t in row]) for row in np.asarray(tokens)]
