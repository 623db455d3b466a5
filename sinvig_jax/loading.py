"""One checkpoint loader for every inference caller: the agent, evaluation and self-play.

`load(workdir)` decides the three things a model for inference needs, by one rule:

* config and weights: `checkpoint.load_for_inference` (latest or best step; its trained parameters);
* the tokenizer (`resolve_tokenizer_path`): the one given, else the config's `tokenizer.path`; a relative
  path is tried from the working directory, then from the checkpoint directory; failing both, the data
  directory's `tokenizer.model` (the one a generated world ships with) when a data directory is given;
* that the tokenizer fits the model (no more ids than `model.vocab_size`).

`resolve_turn_markers` is what a model that finds the utterances in its prompt needs from the tokenizer
(the trainer fills the config with it, `Agent.random` too), beside the rule that pairs them.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import ml_collections

from sinvig_jax import prompts
from sinvig_jax import tokenizer as tk


@dataclasses.dataclass(frozen=True)
class Loaded:
    """A checkpoint loaded for inference: host (numpy) weights, the step, the tokenizer and its file."""

    config: ml_collections.ConfigDict
    variables: Any
    step: int
    tokenizer: tk.Tokenizer
    tokenizer_path: str


def _found(path: str, checkpoint_dir: str | None) -> tuple[str | None, list[str]]:
    """The first existing file of `path` as given and, when relative, under the checkpoint dir."""
    tried = [path] if os.path.isabs(path) or not checkpoint_dir else [path, os.path.join(checkpoint_dir, path)]
    return next((p for p in tried if os.path.isfile(p)), None), tried


def resolve_tokenizer_path(config: ml_collections.ConfigDict, *, checkpoint_dir: str | None = None,
                           override: str | None = None, data_dir: str | None = None) -> str:
    """The tokenizer model file of a checkpoint (see the module docstring); FileNotFoundError naming the
    places looked at when there is none."""
    where = f"checkpoint {checkpoint_dir!r}" if checkpoint_dir else "the checkpoint"
    if override:
        found, tried = _found(override, checkpoint_dir)
        if found is None:
            raise FileNotFoundError(f"tokenizer model {override!r} does not exist (looked at {tried})")
        return found
    path = str(config.get("tokenizer", {}).get("path", "") or "")
    tried: list[str] = []
    if path:
        found, tried = _found(path, checkpoint_dir)
        if found is not None:
            return found
    if data_dir:
        shipped = os.path.join(data_dir, "tokenizer.model")
        if os.path.isfile(shipped):
            return shipped
        tried.append(shipped)
    if not path:
        raise FileNotFoundError(f"{where} names no tokenizer (config.tokenizer.path): pass a tokenizer path "
                                f"(tokenizer_path= / --tokenizer)")
    raise FileNotFoundError(f"tokenizer model {path!r} of {where} does not exist (looked at {tried}); pass a "
                            f"tokenizer path (tokenizer_path= / --tokenizer)")


def check_tokenizer_fits(config: ml_collections.ConfigDict, tokenizer: tk.Tokenizer, what: str = "the model") -> None:
    """ValueError unless the model has an output for every id of the tokenizer."""
    if tokenizer.vocab_size > int(config.model.vocab_size):
        raise ValueError(f"tokenizer has {tokenizer.vocab_size} ids but {what}'s model.vocab_size is "
                         f"{config.model.vocab_size}: wrong tokenizer for this checkpoint?")


def load(checkpoint_dir: str, *, tokenizer_path: str | None = None, data_dir: str | None = None,
         which: str = "latest", weights: str = "auto") -> Loaded:
    """Config, weights and tokenizer of a checkpoint workdir, by the rules of the module docstring."""
    from sinvig_jax.checkpoint import load_for_inference

    config, variables, step = load_for_inference(checkpoint_dir, which=which, weights=weights)
    path = resolve_tokenizer_path(config, checkpoint_dir=checkpoint_dir, override=tokenizer_path, data_dir=data_dir)
    tok = tk.Tokenizer.load(path)
    check_tokenizer_fits(config, tok, checkpoint_dir)
    return Loaded(config=config, variables=variables, step=int(step), tokenizer=tok, tokenizer_path=path)


def resolve_turn_markers(config: ml_collections.ConfigDict, tokenizer: Any) -> None:
    """With model.reply_embed, fills model.turn_markers from the tokenizer (saved with the checkpoint's
    config, so agents and evaluation rebuild the same model), or checks the ones given against it."""
    from sinvig_jax.models.encdec import needs_turn_markers

    if not needs_turn_markers(config.model):
        return
    ids = prompts.speaker_markers(tokenizer)
    given, want = (json.loads(json.dumps(x)) for x in (list(config.model.get("turn_markers", ())), ids))  # as lists
    if not given:
        config.model.turn_markers = ids
    elif given != want:
        raise ValueError(f"model.turn_markers {given} are not this tokenizer's speaker markers {want} "
                         f"({config.tokenizer.path})")
