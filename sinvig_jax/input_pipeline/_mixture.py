"""The training mixture: the sources of `config.data.mixture` (record files or TFDS splits, `_sources`),
each reshuffled every epoch and interleaved by weight (`mixture_index`), an index -> example map
(`_ToExample`), and the counter of skipped records (`_Counter`)."""

from __future__ import annotations

import logging
import sys
import zlib
from collections.abc import Sequence
from typing import Any

import grain
import numpy as np

from data_pipelines import records as rec_lib
from sinvig_jax import tokenizer as tk
from sinvig_jax.input_pipeline._examples import _Unlabeled, sample_example
from sinvig_jax.input_pipeline._sources import RecordSource, open_source, source_location
from sinvig_jax.input_pipeline._tasks import _source_tasks, task_weights

log = logging.getLogger("sinvig_jax.input_pipeline")  # the package's one logger


COUNTER_NAMES = ("examples", "invalid", "unlabeled", "no_task")
_COUNTS_KEY = "_counts"  # per-batch rejection counts, popped by TrainIterator
_REJECT_KEY = "_reject"
_LOG_FIRST = 100  # log every rejection up to this many per process, then every 1000th


def _source_key(name: str) -> int:
    return zlib.crc32(name.encode())


def mixture_sources(config) -> list[tuple[str, float, str]]:
    """Enabled (name, epochs per round, location) of `config.data.mixture`, sorted by name: the location
    is the record file `<data.dir>/<name>.arrayrecord`, or for a `tfds:` key the key itself."""
    out = []
    for name, w in sorted(dict(config.data.mixture).items()):
        if float(w) < 0:
            raise ValueError(f"config.data.mixture.{name}: negative weight {w}")
        if float(w) > 0:
            out.append((name, float(w), source_location(config, name)))
    if not out:
        raise ValueError(f"config.data.mixture {dict(config.data.mixture)} enables no source")
    return out


class _EpochShuffled(grain.MapDataset):
    """Infinite index stream of one source: element i -> int64[3] (source_id, record_index, epoch).

    Epoch e is the permutation `default_rng((seed, e)).permutation(n)`. (grain's `shuffle().repeat()`
    does the same with a Feistel index shuffle, but that costs milliseconds per index for sources of a
    few hundred records; a cached numpy permutation is microseconds at any size.)
    """

    def __init__(self, length: int, seed: int, source_id: int):
        super().__init__()
        if length <= 0:
            raise ValueError(f"mixture source {source_id} is empty")
        self._n, self._seed, self._source_id = int(length), int(seed), int(source_id)
        self._perms: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return sys.maxsize

    def _perm(self, epoch: int) -> np.ndarray:
        perm = self._perms.get(epoch)
        if perm is None:  # reader threads may both compute it: same result, harmless
            perm = np.random.default_rng((self._seed, epoch)).permutation(self._n).astype(np.int64)
            for old in [e for e in list(self._perms) if e < epoch - 1]:
                self._perms.pop(old, None)
            self._perms[epoch] = perm
        return perm

    def __getitem__(self, index):
        if isinstance(index, slice):
            return self.slice(index)
        epoch, j = divmod(int(index), self._n)
        return np.asarray([self._source_id, self._perm(epoch)[j], epoch], np.int64)

    def __getstate__(self):
        return {k: (v if k != "_perms" else {}) for k, v in self.__dict__.items()}

    def __str__(self) -> str:
        return f"_EpochShuffled(n={self._n}, source_id={self._source_id})"


def mixture_index(lengths: Sequence[int], weights: Sequence[float], seeds: Sequence[int]) -> grain.MapDataset:
    """Infinite MapDataset of int64[3] (source_id, record_index, epoch) in mixture order.

    Source i is reshuffled every epoch and appears in proportion weights[i] * lengths[i]
    (`grain.MapDataset.mix` interleaves the sources deterministically in exactly these proportions).
    """
    parts = [_EpochShuffled(n, seed, i) for i, (n, seed) in enumerate(zip(lengths, seeds, strict=True))]
    if len(parts) == 1:
        return parts[0]
    return grain.MapDataset.mix(parts, weights=[w * n for w, n in zip(weights, lengths, strict=True)])


class _ToExample:
    """(source_id, record_index, epoch) -> example dict, or a reject marker (grain map; pickles to workers)."""

    def __init__(self, names: Sequence[str], paths: Sequence[str | RecordSource], tok: tk.Tokenizer, config,
                 seed: int):
        # paths: each source's location (`mixture_sources`) or the source `open_source` opened from it
        self.names = list(names)
        self.sources = [p if not isinstance(p, str) else open_source(config, n, p)
                        for n, p in zip(names, paths, strict=True)]
        self.paths = [s.path for s in self.sources]
        self.tok, self.config, self.seed = tok, config, int(seed)
        unknown = set(_source_tasks(config)) - set(dict(config.data.mixture))  # weight 0 is known, off
        if unknown:
            raise ValueError(f"config.data.source_tasks names {sorted(unknown)}, which are not mixture "
                             f"sources {sorted(dict(config.data.mixture))}")
        self.weights = [task_weights(config, n) for n in self.names]
        for n, w in zip(self.names, self.weights, strict=True):
            if not w:
                raise ValueError(f"no task enabled for mixture source {n!r} (config.data.tasks / source_tasks)")
        self.keys = [_source_key(s.seed_name) for s in self.sources]

    def __call__(self, item: np.ndarray) -> dict[str, Any]:
        sid, idx, epoch = (int(v) for v in item)
        source = self.sources[sid]
        where = source.label(idx)
        raw = source.raw(idx)  # a chunk that does not read: RecordFileError naming the file
        reject = {"source_id": np.int32(sid), "record_index": np.int32(idx)}
        try:
            record = source.decode(raw)
            rng = np.random.default_rng((self.seed, self.keys[sid], epoch, idx))
            record = rec_lib.pick_variant(record, rng)  # a polished game: one of its rewrites per example
            ex = sample_example(record, self.tok, self.config, rng, self.weights[sid])
        except _Unlabeled as e:
            return {_REJECT_KEY: "unlabeled", "msg": f"{where}: {e}", **reject}
        except rec_lib.InvalidRecordError as e:
            return {_REJECT_KEY: "invalid", "msg": f"{where}: {e}", **reject}
        if ex is None:
            return {_REJECT_KEY: "no_task", "msg": f"{where}: no enabled task applies to record {record.name}",
                    **reject}
        ex["source_id"] = np.int32(sid)
        ex["record_index"] = np.int32(idx)
        return ex


class NoValidRecordError(ValueError):
    """A mixture source none of whose records gives a training example."""


# Where a process (or grain worker) reads a shard of a source, it may not see every record of it soon:
# a source is then given up on after this many draws of its size without one example. A source with one
# good record in n survives this in all but about e**-NO_VALID_DRAWS of cases.
NO_VALID_DRAWS = 32


class _Counter:
    """Drops reject markers (counting and logging them) and attaches the counts to each batch.

    Runs in the iterator's own thread (after `to_iter_dataset`), so the counts attached to a batch are
    exactly the records consumed to build it, and they survive `mp_prefetch` inside the batch.

    Until a source gives its first example, it also notes which of its records were rejected: once every
    one of them was (or NO_VALID_DRAWS times its size were drawn in vain), the source can never give a
    batch, and `keep` raises NoValidRecordError naming it and the last reason, instead of skipping forever.
    """

    def __init__(self, sources: Sequence[tuple[str, str, int]] = ()):
        self._pending = np.zeros(len(COUNTER_NAMES), np.int64)
        self._rejected = 0
        self._sources = list(sources)  # (name, path, records) per source_id
        self._unproven: dict[int, tuple[np.ndarray, list[int]]] = {
            i: (np.zeros(n, bool), [0]) for i, (_, _, n) in enumerate(self._sources)}

    def keep(self, ex: dict[str, Any]) -> bool:
        kind = ex.get(_REJECT_KEY)
        if kind is None:
            self._pending[0] += 1
            self._unproven.pop(int(ex.get("source_id", -1)), None)
            return True
        self._pending[COUNTER_NAMES.index(kind)] += 1
        self._rejected += 1
        if self._rejected <= _LOG_FIRST or self._rejected % 1000 == 0:
            log.warning("skipping %s record (%d skipped in this process): %s", kind, self._rejected, ex["msg"])
        sid = int(ex.get("source_id", -1))
        if sid in self._unproven:
            seen, draws = self._unproven[sid]
            seen[int(ex["record_index"])] = True
            draws[0] += 1
            if seen.all() or draws[0] >= NO_VALID_DRAWS * len(seen):
                name, path, n = self._sources[sid]
                how = "all" if seen.all() else f"{int(seen.sum())} read (of {draws[0]} draws)"
                raise NoValidRecordError(
                    f"mixture source {name!r} ({path}) has no valid record: {how} of its {n} records were "
                    f"skipped, the last as {kind}: {ex['msg']}. Fix or regenerate the file, or set "
                    f"data.mixture.{name}=0")
        return False

    def take(self) -> np.ndarray:
        """The counts since the last take (int64[len(COUNTER_NAMES)]), and resets them."""
        out = self._pending.copy()
        self._pending[:] = 0
        return out

    def attach(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        batch[_COUNTS_KEY] = self.take()
        return batch
