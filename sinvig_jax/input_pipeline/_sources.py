"""Where a mixture source's records come from, behind one interface: a plain key is the record file
`<data.dir>/<key>.arrayrecord`; a key `tfds:NAME[/CONFIG]:SPLIT` is a split of a prepared TFDS dataset
in `data.tfds_data_dir` (TFDS's default data dir when empty), read with `tfds.data_source` and mapped
to Records by its dataset's adapter (`data_pipelines.tfds_records`). `open_source` opens either.

A source's shuffles and example draws are keyed by its `seed_name`: a record file's stem; for a split of
the project's own TFDS builder (`sinvig_records`) the split's name, which is the stem of the record file
it was prepared from, so `tfds:sinvig_records/tabletop:train` gives the batches `train` gives; for any
other TFDS split the whole key."""

from __future__ import annotations

import os
from typing import Any

import grain

from data_pipelines import records as rec_lib
from sinvig_jax.fingerprint import file_fingerprint

TFDS_PREFIX = "tfds:"  # data_pipelines.tfds_records.KEY_PREFIX, not imported here: TFDS takes a second to import


def is_tfds(name: str) -> bool:
    return name.startswith(TFDS_PREFIX)


def source_location(config, name: str) -> str:
    """Where mixture source `name` is read from: its record file in data.dir, or (a TFDS key) the key."""
    return name if is_tfds(name) else os.path.join(config.data.dir, f"{name}.arrayrecord")


def file_entry(path: str, records: int) -> dict[str, Any]:
    """What a `TrainIterator` state records of one source file: its record count, size and
    `file_fingerprint`."""
    return {"records": int(records), "bytes": os.path.getsize(path), "sample_sha256": file_fingerprint(path)}


class _FileSource:
    """A record file, read through grain's ArrayRecordDataSource (opened on first read, so it pickles to
    grain workers unopened)."""

    def __init__(self, name: str, path: str):
        self.name, self.path, self.seed_name = name, path, name
        self._data = None
        self._len: int | None = None

    def __len__(self) -> int:
        if self._len is None:
            reader = rec_lib.RecordReader(self.path)  # clear error for a missing or half-written file
            self._len = len(reader)
            reader.close()
        return self._len

    def raw(self, index: int) -> bytes:
        if self._data is None:
            self._data = grain.sources.ArrayRecordDataSource([self.path])
        try:
            return self._data[index]
        except (RuntimeError, OSError) as e:  # a chunk of the file does not read (Riegeli)
            raise rec_lib.file_error(self.path, e) from e

    def decode(self, raw: bytes) -> rec_lib.Record:
        return rec_lib.Record.from_bytes(raw)

    def label(self, index: int) -> str:
        return f"{self.name}.arrayrecord[{index}]"

    def entry(self, records: int) -> dict[str, Any]:
        return file_entry(self.path, records)

    def __getstate__(self):
        return dict(self.__dict__, _data=None)


class _TfdsSource:
    """A split of a prepared TFDS dataset (`data_pipelines.tfds_records.TfdsRecords`)."""

    def __init__(self, name: str, data_dir: str):
        from data_pipelines import tfds_records

        self.name = name
        self.reader = tfds_records.TfdsRecords(name, data_dir or None)
        self.path = str(self.reader)
        key = self.reader.key
        self.seed_name = key.split if key.name == tfds_records.BUILDER_NAME else name

    def __len__(self) -> int:
        return len(self.reader)

    def raw(self, index: int) -> Any:
        return self.reader.raw(index)

    def decode(self, raw: Any) -> rec_lib.Record:
        return self.reader.decode(raw)

    def label(self, index: int) -> str:
        return f"{self.name}[{index}]"

    def entry(self, records: int) -> dict[str, Any]:
        return self.reader.entry(records)


RecordSource = _FileSource | _TfdsSource


def open_source(config, name: str, location: str | None = None) -> RecordSource:
    """Mixture source `name` (read from `location`, by default `source_location(config, name)`)."""
    location = source_location(config, name) if location is None else location
    if is_tfds(location):
        return _TfdsSource(location, str(config.data.get("tfds_data_dir", "") or ""))
    return _FileSource(name, location)


def check_seed_names(sources) -> None:
    """ValueError when two sources would draw the same shuffles and examples (same `seed_name`)."""
    seen: dict[str, str] = {}
    for s in sources:
        if s.seed_name in seen:
            raise ValueError(f"mixture sources {seen[s.seed_name]!r} and {s.name!r} would be shuffled and sampled "
                             f"alike (both keyed {s.seed_name!r}: a {TFDS_PREFIX}sinvig_records split is keyed by "
                             "the stem of the record file it was prepared from); prepare one from a file of "
                             "another name")
        seen[s.seed_name] = s.name
