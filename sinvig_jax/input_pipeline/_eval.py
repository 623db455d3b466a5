"""Evaluation batches: every applicable task's example of each record of a split, in file order,
padded to whole batches (`valid` False on the padding)."""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from data_pipelines import records as rec_lib
from sinvig_jax import tokenizer as tk
from sinvig_jax.input_pipeline._examples import _expand
from sinvig_jax.input_pipeline._mixture import _source_key
from sinvig_jax.input_pipeline._sources import is_tfds, open_source, source_location
from sinvig_jax.prompts import Task

log = logging.getLogger("sinvig_jax.input_pipeline")  # the package's one logger


def _stack(examples: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.stack([e[k] for e in examples]) for k in examples[0]}


def make_eval_batches(config, tokenizer: tk.Tokenizer, split: str, tasks: Sequence[Task | str] = (Task.GUESSER,),
                      max_examples: int | None = None, *, batch_size: int | None = None,
                      process_index: int = 0, process_count: int = 1) -> list[dict[str, np.ndarray]]:
    """Deterministic eval batches of `data.dir/<split>.arrayrecord` (or of the TFDS split a `tfds:` key
    names, `_sources`), in file order, no shuffling.

    Each valid labeled record gives one example per task in `tasks` that applies to it (stop: 'yes'
    and 'no'; the turn of questioner / oracle_answer / stop-'no' is drawn from (shuffle_seed, split,
    record index)), up to `max_examples`. The last batch is padded with copies of the first example
    marked `valid=False`. `batch_size` defaults to data.batch_size (global); with several processes
    each takes its contiguous batch_size / process_count rows of every global batch.
    """
    tasks = [Task(t) for t in tasks]
    batch_size = int(batch_size or config.data.batch_size)
    if batch_size % process_count:
        raise ValueError(f"eval batch_size {batch_size} is not divisible by {process_count} processes")
    path = source_location(config, split)
    if is_tfds(split):
        source = open_source(config, split)
        reader, path, key_name = source.reader, source.path, source.seed_name
    else:
        reader, key_name = rec_lib.RecordReader(path), split
    seed, key = int(config.data.shuffle_seed), _source_key(key_name)
    examples: list[dict[str, np.ndarray]] = []
    skipped = 0
    try:
        for i in range(len(reader)):
            if max_examples is not None and len(examples) >= max_examples:
                break
            try:
                exs = _expand(reader[i], tokenizer, config, np.random.default_rng((seed, key, 0, i)), tasks)
            except rec_lib.InvalidRecordError as e:
                skipped += 1
                log.warning("eval %s: skipping record %d: %s", split, i, e)
                continue
            for ex in exs:
                ex["source_id"], ex["record_index"] = np.int32(0), np.int32(i)
            examples += exs
    finally:
        reader.close()
    if max_examples is not None:
        examples = examples[:max_examples]
    if skipped:
        log.warning("eval %s: skipped %d invalid or unlabeled records of %d", split, skipped, len(reader))
    if not examples:
        raise ValueError(f"{path}: no eval examples for tasks {[t.value for t in tasks]}")
    n_batches = -(-len(examples) // batch_size)
    pad = dict(examples[0], valid=np.bool_(False))
    examples += [pad] * (n_batches * batch_size - len(examples))
    local = batch_size // process_count
    return [_stack(examples[b * batch_size + process_index * local: b * batch_size + (process_index + 1) * local])
            for b in range(n_batches)]
