"""Length buckets: windows of examples sorted by length and cut into batches of a few text widths
(`data.length_buckets`, `dec_length_buckets`, `bucket_window`, `batch_shapes`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import grain
import numpy as np

from sinvig_jax import prompts
from sinvig_jax import tokenizer as tk
from sinvig_jax.input_pipeline._mixture import _COUNTS_KEY, _Counter, _source_key
from sinvig_jax.input_pipeline._tasks import _shapes

_DEC_KEYS = ("dec_inputs", "dec_targets", "dec_mask")
_BUCKET_SALT = _source_key("length_buckets")  # decorrelates the window order from other draws


def _bucket_sizes(sizes: Sequence[int], max_len: int, what: str) -> tuple[int, ...]:
    """Sorted distinct sizes, each in [1, max_len], with max_len appended (so nothing is ever cut)."""
    sizes = [int(s) for s in sizes]
    bad = [s for s in sizes if not 0 < s <= max_len]
    if bad:
        raise ValueError(f"{what} {bad} not in [1, {max_len}]")
    return tuple(sorted(set(sizes) | {max_len}))


def _lengths(tokens: np.ndarray) -> np.ndarray:
    """Per row: 1 + the index of the last non-pad token (0 for an all-pad row)."""
    return np.where(tokens != tk.PAD_ID, np.arange(1, tokens.shape[1] + 1), 0).max(1)


class _BucketedBatchIterDataset(grain.IterDataset):
    """Windowed length bucketing, in place of `.batch(batch_size, drop_remainder=True)`.

    Pulls `window * batch_size` examples, sorts them (stable) by (decoder bucket, encoder length),
    cuts them into `window` batches and emits those in the order `default_rng((seed, salt, w))
    .permutation(window)` of window w. Each batch's `enc_tokens` is cut to the smallest of
    `enc_sizes` >= its longest row, `dec_inputs` / `dec_targets` / `dec_mask` to the smallest of
    `dec_sizes` >= its longest target; every other field is as `.batch` stacks it. The counts the
    window consumed (`counter.take()`) go to the window's first emitted batch, zeros to the others.
    """

    def __init__(self, parent: grain.IterDataset, batch_size: int, window: int, enc_sizes: tuple[int, ...],
                 dec_sizes: tuple[int, ...], seed: int, counter: _Counter,
                 shapes: tuple[tuple[int, int], ...] | None = None):
        super().__init__(parent)
        self.batch_size, self.window = int(batch_size), int(window)
        self.enc_sizes, self.dec_sizes, self.seed, self.counter = enc_sizes, dec_sizes, int(seed), counter
        self.shapes = shapes  # allowed (enc, dec) widths (`batch_shapes`); None: every pair of sizes

    def widths(self, enc_len: int, dec_len: int) -> tuple[int, int]:
        """The (encoder, decoder) widths of a batch whose longest rows are enc_len / dec_len."""
        enc_w, dec_w = prompts.bucket(enc_len, self.enc_sizes), prompts.bucket(dec_len, self.dec_sizes)
        if self.shapes is None:
            return enc_w, dec_w
        return min((s for s in self.shapes if s[0] >= enc_w and s[1] >= dec_w), key=lambda s: (s[0] + s[1], s[0]))

    def __iter__(self) -> _BucketedBatchIterator:
        return _BucketedBatchIterator(self._parent.__iter__(), self)

    def __str__(self) -> str:
        return (f"BucketedBatchIterDataset(batch_size={self.batch_size}, window={self.window}, "
                f"enc={self.enc_sizes}, dec={self.dec_sizes}, shapes={self.shapes})")


class _BucketedBatchIterator(grain.DatasetIterator):
    """State: {'parent': the parent's state at the start of the current window, 'window': its
    number, 'emitted': how many of its batches were returned}. `set_state` re-reads that window from
    the parent and skips the emitted batches (their counts were already taken), so resuming is exact;
    between windows the state is the parent's current state with emitted 0."""

    def __init__(self, parent: grain.DatasetIterator, spec: _BucketedBatchIterDataset):
        super().__init__(parent)
        self._spec = spec
        self._window = 0  # number of the next window to read
        self._start: Any = None  # parent state at the start of the current window
        self._emitted = 0
        self._batches: list[dict[str, np.ndarray]] = []  # the current window's batches not yet returned

    def _read_window(self, skip: int) -> None:
        spec = self._spec
        self._start = self._parent.get_state()
        examples = []
        for _ in range(spec.window * spec.batch_size):
            try:
                examples.append(next(self._parent))
            except StopIteration:
                break
        counts = spec.counter.take()
        n = len(examples) // spec.batch_size
        if not n:
            raise StopIteration
        cols = {k: np.stack([e[k] for e in examples[: n * spec.batch_size]]) for k in examples[0]}
        enc_len = _lengths(cols["enc_tokens"])
        dec_len = np.maximum(_lengths(cols["dec_inputs"]), _lengths(cols["dec_targets"]))
        dec_bucket = np.searchsorted(spec.dec_sizes, dec_len)
        order = np.lexsort((np.arange(len(enc_len)), enc_len, dec_bucket))  # the last key sorts first
        batches = []
        for b in range(n):
            rows = order[b * spec.batch_size:(b + 1) * spec.batch_size]
            enc_w, dec_w = spec.widths(int(enc_len[rows].max()), int(dec_len[rows].max()))
            batch = {k: v[rows] for k, v in cols.items()}  # fancy indexing: fresh contiguous arrays
            batch["enc_tokens"] = np.ascontiguousarray(batch["enc_tokens"][:, :enc_w])
            for k in _DEC_KEYS:
                batch[k] = np.ascontiguousarray(batch[k][:, :dec_w])
            batch[_COUNTS_KEY] = np.zeros_like(counts)
            batches.append(batch)
        perm = np.random.default_rng((spec.seed, _BUCKET_SALT, self._window)).permutation(n)
        batches = [batches[i] for i in perm]
        batches[0][_COUNTS_KEY] = counts
        self._batches, self._emitted = batches[skip:], min(skip, n)
        self._window += 1

    def __next__(self) -> dict[str, np.ndarray]:
        if not self._batches:
            self._read_window(0)
        self._emitted += 1
        return self._batches.pop(0)

    def get_state(self) -> dict[str, Any]:
        if self._batches:
            return {"parent": self._start, "window": self._window - 1, "emitted": self._emitted}
        return {"parent": self._parent.get_state(), "window": self._window, "emitted": 0}

    def set_state(self, state: dict[str, Any]) -> None:
        self._parent.set_state(state["parent"])
        self._window, self._batches = int(state["window"]), []
        self._spec.counter.take()  # counts read ahead before the restore belong to no batch
        if int(state["emitted"]):
            self._read_window(int(state["emitted"]))

    def __str__(self) -> str:
        return str(self._spec).replace("IterDataset", "Iterator", 1)


def length_buckets(config) -> tuple[int, tuple[int, ...], tuple[int, ...]] | None:
    """(bucket_window, encoder sizes, decoder sizes) of `config.data`, or None when bucketing is off
    (data.bucket_window 0, or both size lists empty). Each size list ends with the model's maximum
    length (added if absent); an empty list keeps that side at its maximum."""
    d = config.data
    window = int(d.get("bucket_window", 0) or 0)
    enc, dec = tuple(d.get("length_buckets", ()) or ()), tuple(d.get("dec_length_buckets", ()) or ())
    if window < 0:
        raise ValueError(f"data.bucket_window {window} < 0")
    if not window or not (enc or dec):
        return None
    _, max_enc, max_dec = _shapes(config)
    return (window, _bucket_sizes(enc, max_enc, "data.length_buckets"),
            _bucket_sizes(dec, max_dec, "data.dec_length_buckets"))


def batch_shapes(config) -> tuple[tuple[int, int], ...] | None:
    """The allowed (encoder, decoder) batch widths of `config.data.batch_shapes`, sorted, with the
    maximal pair added; None when the list is empty (every pair of the bucket sizes) or bucketing is
    off. Each pair must be two of the bucket sizes (`length_buckets`)."""
    buckets = length_buckets(config)
    listed = tuple(config.data.get("batch_shapes", ()) or ())
    if buckets is None or not listed:
        return None
    _, enc_sizes, dec_sizes = buckets
    out = set()
    for pair in listed:
        pair = tuple(pair)
        if len(pair) != 2 or pair[0] not in enc_sizes or pair[1] not in dec_sizes:
            raise ValueError(f"data.batch_shapes: {pair!r} is not an (encoder, decoder) pair of the bucket sizes "
                             f"{enc_sizes} x {dec_sizes}")
        out.add((int(pair[0]), int(pair[1])))
    return tuple(sorted(out | {(enc_sizes[-1], dec_sizes[-1])}))
