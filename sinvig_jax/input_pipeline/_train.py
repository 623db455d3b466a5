"""`make_train_iterator`: the mixture, this process's shard, examples, batches (fixed or bucketed
widths), grain workers and the checkpointable `TrainIterator`, assembled."""

from __future__ import annotations

import logging

import grain

from sinvig_jax import tokenizer as tk
from sinvig_jax.input_pipeline._buckets import _BucketedBatchIterDataset, batch_shapes, length_buckets
from sinvig_jax.input_pipeline._mixture import _Counter, _source_key, _ToExample, mixture_index, mixture_sources
from sinvig_jax.input_pipeline._sources import check_seed_names, open_source
from sinvig_jax.input_pipeline._state import TrainIterator

log = logging.getLogger("sinvig_jax.input_pipeline")  # the package's one logger


def _process(process_index: int | None, process_count: int | None) -> tuple[int, int]:
    if process_index is None or process_count is None:
        import jax  # only here: grain workers import this module and must not start JAX

        process_index = jax.process_index() if process_index is None else process_index
        process_count = jax.process_count() if process_count is None else process_count
    if not 0 <= process_index < process_count:
        raise ValueError(f"process_index {process_index} not in [0, {process_count})")
    return process_index, process_count


def make_train_iterator(config, tokenizer: tk.Tokenizer, *, process_index: int | None = None,
                        process_count: int | None = None) -> TrainIterator:
    """Infinite iterator of this process's training batches (leading dim batch_size // process_count).

    Deterministic given config.data.shuffle_seed; `config.data.num_workers` grain worker processes
    (0 = in-process, with `config.data.get('read_threads', 2)` reader threads).

    With length buckets on (`length_buckets(config)`: data.bucket_window > 0 and data.length_buckets /
    data.dec_length_buckets) the batches' text widths vary (see "Length buckets" in the module
    docstring); that needs process_count == 1 for now (ValueError otherwise), since every process
    would bucket its own shard and the per-process shapes of one global batch could differ.
    """
    process_index, process_count = _process(process_index, process_count)
    global_batch = int(config.data.batch_size)
    if global_batch % process_count:
        raise ValueError(f"data.batch_size {global_batch} is not divisible by {process_count} processes")
    batch = global_batch // process_count
    sources = mixture_sources(config)
    names = [n for n, _, _ in sources]
    opened = [open_source(config, n, p) for n, _, p in sources]  # a record file or a TFDS split
    paths = [s.path for s in opened]
    lengths = []
    for source in opened:
        lengths.append(len(source))  # clear error for a missing or half-written file, an unknown TFDS split
        if not lengths[-1]:
            raise ValueError(f"mixture source {source.path} holds no records")
    check_seed_names(opened)
    seed = int(config.data.shuffle_seed)
    index = mixture_index(lengths, [w for _, w, _ in sources],
                          [seed * 1_000_003 + _source_key(s.seed_name) for s in opened])
    ds = index[process_index::process_count].map(_ToExample(names, opened, tokenizer, config, seed))
    threads = int(config.data.get("read_threads", 2))
    counter = _Counter(list(zip(names, paths, lengths, strict=True)))
    it = (ds.to_iter_dataset(grain.ReadOptions(num_threads=threads, prefetch_buffer_size=max(16, 2 * batch)))
          .filter(counter.keep))
    buckets = length_buckets(config)
    if buckets is None:
        it = it.batch(batch, drop_remainder=True).map(counter.attach)
    else:
        if process_count > 1:
            raise ValueError("data.length_buckets needs process_count == 1 for now (each process would "
                             f"bucket its own shard, so batch shapes would differ across the {process_count} "
                             "processes); set data.bucket_window=0")
        window, enc_sizes, dec_sizes = buckets
        it = _BucketedBatchIterDataset(it, batch, window, enc_sizes, dec_sizes, seed, counter, batch_shapes(config))
    workers = int(config.data.num_workers)
    if workers > 0:
        # Bucketing reads a whole window before its first batch (each worker buckets its own slice):
        # buffer a window so that the read overlaps the training steps on the previous one.
        per_worker = 2 if buckets is None else max(2, buckets[0])
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=workers, per_worker_buffer_size=per_worker))
    train_it = TrainIterator(iter(it), [(n, w, ln) for (n, w, _), ln in zip(sources, lengths, strict=True)],
                             {n: s.entry(ln) for n, s, ln in zip(names, opened, lengths, strict=True)})
    log.info("mixture: %s (weights are epochs per round: a bigger file takes a bigger share)", ", ".join(
        f"{name} {n} records x {w:g} = {100 * w * n / train_it.examples_per_round:.1f}% of examples"
        for name, w, n in train_it.sources))
    return train_it
