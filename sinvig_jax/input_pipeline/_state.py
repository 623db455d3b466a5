"""The training iterator and its checkpointable state: the grain position, the skipped-record counters
and the source files it reads (`_sources.file_entry`), checked on resume."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import grain
import numpy as np

from sinvig_jax.input_pipeline._mixture import _COUNTS_KEY, COUNTER_NAMES


class TrainIterator(grain.DatasetIterator):
    """The training batches: a grain iterator that also counts skipped records (checkpointable)."""

    def __init__(self, parent: grain.DatasetIterator, sources: Sequence[tuple[str, float, int]],
                 files: Mapping[str, Mapping[str, Any]] | None = None):
        super().__init__(parent)
        self.sources = list(sources)  # (name, epochs per round, length)
        # per source name: `file_entry` ({"records", "bytes", "sample_sha256"}), saved with the state so
        # that a resume on other files (a regenerated or grown split) is refused instead of silently
        # reading other batches than the run it continues
        self.files = {name: dict(entry) for name, entry in (files or {}).items()}
        self.counters = dict.fromkeys(COUNTER_NAMES, 0)

    def __next__(self) -> dict[str, np.ndarray]:
        batch = next(self._parent)
        counts = batch.pop(_COUNTS_KEY)
        for name, c in zip(COUNTER_NAMES, counts, strict=True):
            self.counters[name] += int(c)
        return batch

    def get_state(self) -> dict[str, Any]:
        return {"pipeline": self._parent.get_state(), "counters": dict(self.counters), "files": self.files}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restores a position saved by get_state. ValueError when the state was saved on other source
        files (another record count, byte size or sampled content, `file_fingerprint`; states saved
        before the files were recorded are not checked, those saved before the fingerprint are checked
        on the size): the position indexes a shuffle of those files, so the batches would not be the ones
        the saved run went on to read."""
        then, now = state.get("files") or {}, self.files
        changed = [f"{name}: {_describe(then.get(name), now.get(name))} then, "
                   f"{_describe(now.get(name), then.get(name))} now"
                   for name in sorted(set(then) | set(now)) if _differ(then.get(name), now.get(name))]
        if then and now and changed:  # (a state saved before the files were recorded is not checked)
            raise ValueError("the training data changed since this iterator state was saved (" + "; ".join(changed)
                             + "): resuming would read other batches than the run it continues. Resume on the "
                             "files it was trained on, or start a new workdir (train.init_from= starts from "
                             "its weights)")
        self._parent.set_state(state["pipeline"])
        self.counters = {k: int(state["counters"].get(k, 0)) for k in COUNTER_NAMES}

    @property
    def examples_per_round(self) -> int:
        return int(round(sum(w * n for _, w, n in self.sources)))

    def __str__(self) -> str:
        return f"TrainIterator(sources={self.sources})"


def _differ(a: Mapping[str, Any] | None, b: Mapping[str, Any] | None) -> bool:
    """Whether two `TrainIterator.files` entries name other files; only the fields both have count (a
    state saved before the content fingerprint was recorded has records and bytes only)."""
    if a is None or b is None:
        return a is not b
    return any(a[k] != b[k] for k in set(a) & set(b))


def _describe(entry: Mapping[str, Any] | None, other: Mapping[str, Any] | None = None) -> str:
    if entry is None:
        return "absent"
    out = f"{entry['records']} records in {entry['bytes']} bytes"
    same_size = other is not None and all(entry.get(k) == other.get(k) for k in ("records", "bytes"))
    if same_size and "sample_sha256" in entry:  # the size alone would not tell them apart
        out += f" with sampled sha256 {entry['sample_sha256'][:16]}"
    return out
