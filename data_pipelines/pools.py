"""Self-play pools: the unlabeled images `python -m sinvig_jax.selfplay --pool SPEC` plays on, streamed.

A SPEC is one of
    PATH.arrayrecord                          a Record file (e.g. from `data_pipelines.convert`)
    sa1b:PATH[,PATH...]                       SA-1B tar shards / directories (data_pipelines/sa1b.py)
    openimages:CSV[,CLASSES]:IMAGE_ROOT       an OpenImages box CSV, its class descriptions, the jpgs
and several SPECs make one pool, in the order given. Every image has a stable index (a Record file's
order; SA-1B's units in name order and images by id; the CSV's ImageID order), so a pool is sharded and
resumed by index like a Record file (`chunked.shard_chunks`), and `read(indices)` streams the images of
increasing indices without holding the pool: a CSV is parsed row by row, an SA-1B unit's member table is
the most it keeps. Images that cannot be read or keep no box are rejected by reason, as converters do
(`data_pipelines._common`), and reported with their index so a chunk can count them.

A streamed CSV must be sorted by ImageID (the official files are): an ImageID that is not greater than
the one before is rejected (`bad_annotation`), as the grouping of its rows could not be trusted.
"""

from __future__ import annotations

import bisect
import csv
import hashlib
import os
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

from data_pipelines import detection, sa1b
from data_pipelines._common import BAD_ANNOTATION, ConversionStats, ImageStore, open_text
from data_pipelines.records import Record, RecordReader
from sinvig_jax.fingerprint import file_fingerprint

KINDS = ("sa1b", "openimages")


class PoolSpecError(ValueError):
    """A --pool SPEC that does not parse or names no data; the message says which part."""


class _Stats(ConversionStats):
    """ConversionStats that also remember the reason of the last rejection."""

    last: tuple[str, str] = ("", "")

    def reject(self, reason: str, message: str) -> None:
        super().reject(reason, message)
        self.last = (reason, message)


Item = tuple[int, Record | None, str, str]  # (index, record or None, rejection reason, message)


class Pool:
    """A pool of unlabeled images with a stable index."""

    name: str = ""

    def __len__(self) -> int:
        raise NotImplementedError

    def describe(self) -> dict[str, Any]:
        """What defines the pool's records besides its files' content (kind, filters): JSON-able."""
        raise NotImplementedError

    def fingerprint(self) -> str:
        """A cheap content identity of the pool's files (sizes and sampled bytes, never a full read)."""
        raise NotImplementedError

    def read(self, indices: Iterable[int]) -> Iterator[Item]:
        """One item per index (increasing), streaming."""
        raise NotImplementedError

    def close(self) -> None:
        pass


class RecordFilePool(Pool):
    """A Record file: random access; a record that does not decode raises (as selfplay always did)."""

    def __init__(self, path: str):
        self.path = path
        self.name = os.path.basename(path)
        self._reader = RecordReader(path)  # FileNotFoundError / RecordFileError name the file

    def __len__(self) -> int:
        return len(self._reader)

    def describe(self) -> dict[str, Any]:
        return {"kind": "records", "file": self.name}

    def fingerprint(self) -> str:
        return file_fingerprint(self.path)

    def read(self, indices: Iterable[int]) -> Iterator[Item]:
        for i in indices:
            yield i, self._reader[i], "", ""

    def close(self) -> None:
        self._reader.close()


class Sa1bPool(Pool):
    """SA-1B tar shards / directories (data_pipelines/sa1b.py), filtered by `filters`."""

    def __init__(self, paths: Sequence[str], filters: sa1b.BoxFilters, *, verify_images: bool = True,
                 counts: dict[str, int] | None = None):
        self.units = sa1b.find_units(paths)
        self.filters, self.verify_images = filters, verify_images
        self.name = "sa1b"
        self._counts: list[int] | None = None
        known = counts or {}
        if all(u.key in known for u in self.units):
            self._counts = [int(known[u.key]) for u in self.units]

    def unit_counts(self) -> dict[str, int]:
        """{unit key: images}: a tar's member table is read once for it, a directory listed."""
        if self._counts is None:
            counts = []
            for u in self.units:
                index = sa1b.UnitIndex(u)
                counts.append(len(index))
                index.close()
            self._counts = counts
        return {u.key: n for u, n in zip(self.units, self._counts, strict=True)}

    def __len__(self) -> int:
        return sum(self.unit_counts().values())

    def describe(self) -> dict[str, Any]:
        return {"kind": "sa1b", "filters": self.filters.as_dict()}

    def fingerprint(self) -> str:
        h = hashlib.sha256()
        for u, n in zip(self.units, self._ensure(), strict=True):
            h.update(f"{os.path.basename(u.path)}:{os.path.getsize(u.path) if u.is_tar else '-'}:{n}\n".encode())
        return h.hexdigest()

    def _ensure(self) -> list[int]:
        self.unit_counts()
        assert self._counts is not None
        return self._counts

    def read(self, indices: Iterable[int]) -> Iterator[Item]:
        stats = _Stats(keep_examples=0)
        for i, rec in sa1b.iter_indexed(self.units, indices, filters=self.filters, verify_images=self.verify_images,
                                        stats=stats, counts=self._ensure()):
            yield (i, rec, "", "") if rec is not None else (i, None, *stats.last)


class OpenImagesPool(Pool):
    """An OpenImages box CSV (sorted by ImageID) with its class names and image root."""

    def __init__(self, csv_path: str, classes: str | None, image_root: str, *, include_crowd: bool = False,
                 verify_images: bool = True, counts: dict[str, int] | None = None):
        for what, p, isdir in (("box CSV", csv_path, False), ("class descriptions", classes, False),
                               ("image root", image_root, True)):
            if p and not (os.path.isdir(p) if isdir else os.path.isfile(p)):
                raise PoolSpecError(f"openimages: {what} {p} does not exist")
        self.csv_path, self.classes, self.image_root = csv_path, classes, image_root
        self.include_crowd, self.verify_images = include_crowd, verify_images
        self.name = "openimages"
        self._key = f"{csv_path}:{os.path.getsize(csv_path)}"
        self._count = int(counts[self._key]) if counts and self._key in counts else None

    def _groups(self) -> Iterator[tuple[str, list[dict[str, str]] | None]]:
        """(ImageID, its rows) per run of rows of one ImageID, in file order; rows None for a run whose
        ImageID is not greater than the previous one's (the file is not sorted)."""
        prev = None
        with open_text(self.csv_path) as f:
            reader = csv.DictReader(f)
            if reader.fieldnames is None or "ImageID" not in reader.fieldnames:
                raise PoolSpecError(f"openimages: {self.csv_path} has no ImageID column (header "
                                    f"{reader.fieldnames}); expected an OpenImages *-annotations-bbox.csv")
            group: list[dict[str, str]] = []
            for row in reader:
                if group and row["ImageID"] != group[0]["ImageID"]:
                    yield self._checked(prev, group)
                    prev = group[0]["ImageID"]
                    group = []
                group.append(row)
            if group:
                yield self._checked(prev, group)

    @staticmethod
    def _checked(prev: str | None, group: list[dict[str, str]]) -> tuple[str, list[dict[str, str]] | None]:
        image_id = group[0]["ImageID"]
        return image_id, (group if prev is None or image_id > prev else None)

    def unit_counts(self) -> dict[str, int]:
        if self._count is None:
            self._count = sum(1 for _ in self._groups())
        return {self._key: self._count}

    def __len__(self) -> int:
        return sum(self.unit_counts().values())

    def describe(self) -> dict[str, Any]:
        return {"kind": "openimages", "include_crowd": self.include_crowd}

    def fingerprint(self) -> str:
        h = hashlib.sha256(file_fingerprint(self.csv_path).encode())
        if self.classes:
            h.update(file_fingerprint(self.classes).encode())
        return h.hexdigest()

    def read(self, indices: Iterable[int]) -> Iterator[Item]:
        want = iter(indices)
        nxt = next(want, None)
        if nxt is None:
            return
        names = detection.load_class_names(self.classes)
        images = ImageStore(self.image_root, verify=self.verify_images, cache_size=1)
        stats = _Stats(keep_examples=0)
        source = "openimages"
        for i, (image_id, rows) in enumerate(self._groups()):
            if i != nxt:
                continue
            name = f"{source}:{image_id}"
            if rows is None:
                stats.reject(BAD_ANNOTATION, f"record {name}: ImageID out of order in {self.csv_path} (a streamed "
                                             "pool needs the CSV sorted by ImageID, as the official files are)")
                rec = None
            else:
                rec = stats.guard(name, lambda rows=rows, image_id=image_id, name=name: detection._build_oi(
                    image_id, rows, names, self.include_crowd, name, images, source))
            yield (i, rec, "", "") if rec is not None else (i, None, *stats.last)
            nxt = next(want, None)
            if nxt is None:
                return
        raise IndexError(f"openimages: index {nxt} is past the {self.csv_path}'s images")


class ConcatPool(Pool):
    """Several pools as one: indices run through the first, then the next."""

    def __init__(self, pools: Sequence[Pool]):
        self.pools = list(pools)
        self.name = "+".join(p.name for p in self.pools)

    def _offsets(self) -> list[int]:
        out = [0]
        for p in self.pools:
            out.append(out[-1] + len(p))
        return out

    def __len__(self) -> int:
        return self._offsets()[-1]

    def unit_counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for p in self.pools:
            out.update(getattr(p, "unit_counts", lambda: {})())
        return out

    def describe(self) -> dict[str, Any]:
        return {"kind": "concat", "pools": [p.describe() for p in self.pools]}

    def fingerprint(self) -> str:
        return hashlib.sha256("".join(p.fingerprint() for p in self.pools).encode()).hexdigest()

    def read(self, indices: Iterable[int]) -> Iterator[Item]:
        offsets = self._offsets()
        pending: list[int] = []
        current = 0

        def flush(k: int) -> Iterator[Item]:
            for i, rec, reason, msg in self.pools[k].read([j - offsets[k] for j in pending]):
                yield i + offsets[k], rec, reason, msg

        for i in indices:
            k = bisect.bisect_right(offsets, i) - 1
            if k >= len(self.pools):
                raise IndexError(f"pool index {i} is past the pool's {offsets[-1]} images")
            if k != current and pending:
                yield from flush(current)
                pending = []
            current = k
            pending.append(i)
        if pending:
            yield from flush(current)

    def close(self) -> None:
        for p in self.pools:
            p.close()


def parse_spec(spec: str) -> tuple[str, list[str]]:
    """(kind, fields) of one SPEC: ('records', [path]), ('sa1b', [paths...]) or ('openimages', [csv,
    classes or '', image_root])."""
    kind, sep, rest = spec.partition(":")
    if not sep or kind not in KINDS:
        return "records", [spec]
    if kind == "sa1b":
        paths = [p for p in rest.split(",") if p]
        if not paths:
            raise PoolSpecError(f"--pool {spec!r}: sa1b:PATH[,PATH...] needs a path")
        return kind, paths
    parts = rest.split(":")
    if len(parts) != 2 or not parts[0] or not parts[1]:
        raise PoolSpecError(f"--pool {spec!r}: expected openimages:CSV[,CLASSES]:IMAGE_ROOT (paths without ':')")
    files = parts[0].split(",")
    if len(files) > 2:
        raise PoolSpecError(f"--pool {spec!r}: openimages takes one box CSV and at most one class-descriptions CSV")
    return kind, [files[0], files[1] if len(files) == 2 else "", parts[1]]


def open_pool(specs: str | Sequence[str], *, filters: sa1b.BoxFilters | None = None, include_crowd: bool = False,
              verify_images: bool = True, counts: dict[str, int] | None = None) -> Pool:
    """The pool of one or several SPECs (see the module docstring). `counts` ({unit key: images}, from an
    earlier `unit_counts()` of the same files) spares a streamed source its counting pass."""
    specs = [specs] if isinstance(specs, str) else list(specs)
    if not specs:
        raise PoolSpecError("no --pool given")
    pools: list[Pool] = []
    try:
        for spec in specs:
            kind, fields = parse_spec(spec)
            if kind == "records":
                pools.append(RecordFilePool(fields[0]))
            elif kind == "sa1b":
                pools.append(Sa1bPool(fields, filters or sa1b.BoxFilters(), verify_images=verify_images,
                                      counts=counts))
            else:
                pools.append(OpenImagesPool(fields[0], fields[1] or None, fields[2], include_crowd=include_crowd,
                                            verify_images=verify_images, counts=counts))
    except BaseException:
        for p in pools:
            p.close()
        raise
    return pools[0] if len(pools) == 1 else ConcatPool(pools)

