"""The one record format every source is converted into.

A `Record` is one interaction example: an image with its object boxes, optionally a target object, an
initial request and a clarification dialogue, a caption and free-form metadata. Every reader
(tabletop world, InViG, GuessWhat?!, RefCOCO, VisDial, detection sets) and the self-play generator
produce Records; the grain input pipeline consumes them. Nothing else crosses that boundary.

Schema (serialised with msgpack, one Record per ArrayRecord entry):

  image     bytes      encoded PNG or JPEG of the ORIGINAL image
  width     int        original image width in pixels
  height    int        original image height in pixels
  image_id  str        stable id, unique within a source
  boxes     [N, 4]     float32 pixel xyxy boxes of objects (N may be 0 only for caption-only data)
  labels    list[str]  optional per-box labels ('' / empty list when unknown)
  target    int        index into boxes of the referred object, -1 when unlabeled
  request   str        the human's initial request ('' when unlabeled)
  turns     list[(question, answer)]  clarification dialogue, oldest first
  caption   str        optional caption ('' when absent)
  source    str        dataset name, e.g. 'tabletop', 'invig', 'guesswhat', 'selfplay_r1'
  meta      dict       JSON-able extras (the tabletop scene graph, splits, style, polish variant...)

Files are written atomically: records go to `<path>.tmp-<pid>` and are renamed onto `<path>` only
after the writer is closed, so a crash never leaves a partial file under the final name. The next write
of `<path>` removes the temp files that killed writers of it left (`remove_stale_temps`).
"""

from __future__ import annotations

import dataclasses
import io
import logging
import os
import re
from collections.abc import Iterable, Iterator
from typing import Any

import msgpack
import numpy as np
from PIL import Image

log = logging.getLogger(__name__)

_FORMAT_VERSION = 1


class InvalidRecordError(ValueError):
    """A record that must not be trained on; the message names the record and the problem."""


@dataclasses.dataclass
class Record:
    image: bytes
    width: int
    height: int
    image_id: str
    boxes: np.ndarray
    labels: list[str] = dataclasses.field(default_factory=list)
    target: int = -1
    request: str = ""
    turns: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    caption: str = ""
    source: str = ""
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        self.boxes = np.asarray(self.boxes, np.float32).reshape(-1, 4)
        self.turns = [(str(q), str(a)) for q, a in self.turns]
        self.width, self.height, self.target = int(self.width), int(self.height), int(self.target)

    @property
    def name(self) -> str:
        return f"{self.source or '?'}:{self.image_id}"

    @property
    def target_box(self) -> np.ndarray | None:
        return None if self.target < 0 else self.boxes[self.target]

    @property
    def labeled(self) -> bool:
        return self.target >= 0 and bool(self.request)

    # -- serialisation ------------------------------------------------------------------------
    def to_bytes(self) -> bytes:
        return msgpack.packb(
            {
                "v": _FORMAT_VERSION,
                "image": self.image,
                "width": self.width,
                "height": self.height,
                "image_id": self.image_id,
                "boxes": self.boxes.astype(np.float32).tobytes(),
                "labels": list(self.labels),
                "target": self.target,
                "request": self.request,
                "turns": [list(t) for t in self.turns],
                "caption": self.caption,
                "source": self.source,
                "meta": self.meta,
            },
            use_bin_type=True,
        )

    @classmethod
    def from_bytes(cls, data: bytes) -> Record:
        try:
            d = msgpack.unpackb(data, raw=False)
            if d.get("v") != _FORMAT_VERSION:
                raise InvalidRecordError(f"unsupported record format version {d.get('v')!r}")
            return cls(
                image=d["image"],
                width=d["width"],
                height=d["height"],
                image_id=d["image_id"],
                boxes=np.frombuffer(d["boxes"], np.float32).reshape(-1, 4).copy(),
                labels=d["labels"],
                target=d["target"],
                request=d["request"],
                turns=[tuple(t) for t in d["turns"]],
                caption=d["caption"],
                source=d["source"],
                meta=d["meta"],
            )
        except InvalidRecordError:
            raise
        except Exception as e:  # msgpack / key / shape errors all mean a corrupt entry
            raise InvalidRecordError(f"undecodable record bytes ({type(e).__name__}: {e})") from e

    # -- validation ---------------------------------------------------------------------------
    def decode_image(self) -> Image.Image:
        """The RGB image; raises InvalidRecordError when the bytes do not decode."""
        try:
            img = Image.open(io.BytesIO(self.image))
            img.load()
        except Exception as e:
            raise InvalidRecordError(f"record {self.name}: image does not decode ({e})") from e
        return img.convert("RGB")

    def validate(self, *, require_dialogue: bool = False, check_image: bool = True) -> Record:
        """Checks the record; returns it, or raises InvalidRecordError naming it and the problem."""
        bad = lambda msg: InvalidRecordError(f"record {self.name}: {msg}")  # noqa: E731
        if self.width <= 0 or self.height <= 0:
            raise bad(f"non-positive image size {self.width}x{self.height}")
        if check_image:
            img = self.decode_image()
            if img.size != (self.width, self.height):
                raise bad(f"image is {img.size[0]}x{img.size[1]} but record says {self.width}x{self.height}")
        b = self.boxes
        if not np.all(np.isfinite(b)):
            raise bad("non-finite box coordinates")
        if len(b):
            if np.any(b[:, 2] <= b[:, 0]) or np.any(b[:, 3] <= b[:, 1]):
                i = int(np.argmax((b[:, 2] <= b[:, 0]) | (b[:, 3] <= b[:, 1])))
                raise bad(f"degenerate box {i}: {b[i].tolist()}")
            tol = 1.0  # one pixel of slack for datasets that store inclusive pixel coordinates
            outside = (b[:, 0] < -tol) | (b[:, 1] < -tol) | (b[:, 2] > self.width + tol) | (b[:, 3] > self.height + tol)
            if np.any(outside):
                i = int(np.argmax(outside))
                raise bad(f"box {i} {b[i].tolist()} lies outside the {self.width}x{self.height} image")
        if self.labels and len(self.labels) != len(b):
            raise bad(f"{len(self.labels)} labels for {len(b)} boxes")
        if self.target >= len(b) or self.target < -1:
            raise bad(f"target index {self.target} out of range for {len(b)} boxes")
        if require_dialogue:
            if self.target < 0:
                raise bad("no target object")
            if not self.request.strip():
                raise bad("empty initial request")
            for k, (q, a) in enumerate(self.turns):
                if not q.strip() or not a.strip():
                    raise bad(f"empty question or answer in turn {k}")
        return self


# -- dialogue variants -------------------------------------------------------------------------
# A polished game (sinvig_jax.polish) carries its accepted rewrites in meta["variants"]:
# [{"variant": "enriched" | "simplified" | ..., "request": str, "turns": [[q, a], ...]}, ...].


def variants(record: Record) -> list[Record]:
    """The record once per dialogue variant in its meta (itself alone when it has none)."""
    out = []
    for v in record.meta.get("variants") or ():
        try:
            out.append(dataclasses.replace(record, request=str(v["request"]),
                                           turns=[(str(q), str(a)) for q, a in v["turns"]]))
        except (KeyError, TypeError, ValueError) as e:
            raise InvalidRecordError(f"record {record.name}: malformed meta.variants entry {v!r} ({e})") from e
    return out or [record]


def pick_variant(record: Record, rng: np.random.Generator) -> Record:
    """One of the record's dialogue variants, drawn with `rng` (the paper draws one per example); a
    record without variants is returned as it is and draws nothing from `rng`."""
    if not record.meta.get("variants"):
        return record
    options = variants(record)
    return options[int(rng.integers(len(options)))]


# -- files -------------------------------------------------------------------------------------


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_stale_temps(path: str | os.PathLike) -> list[str]:
    """Removes `<path>.tmp-<pid>` files left by writers of `path` that died (no such process) or by an
    earlier process of this pid (this one has not started its write yet); returns the names removed.
    Called by each atomic writer before it writes `path`; a live writer's temp file is kept."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    pattern = re.compile(re.escape(os.path.basename(path)) + r"\.tmp-(\d+)")
    removed = []
    try:
        names = os.listdir(folder)
    except FileNotFoundError:
        return removed
    for name in names:
        m = pattern.fullmatch(name)
        if m and (int(m.group(1)) == os.getpid() or not _pid_alive(int(m.group(1)))):
            try:
                os.remove(os.path.join(folder, name))
            except FileNotFoundError:  # another writer removed it first
                continue
            removed.append(name)
            log.info("removed %s, left by a writer that was killed", os.path.join(folder, name))
    return removed


def write_records(path: str | os.PathLike, records: Iterable[Record]) -> int:
    """Writes records to an ArrayRecord file atomically; returns the number written."""
    from array_record.python import array_record_module as ar

    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    remove_stale_temps(path)
    tmp = f"{path}.tmp-{os.getpid()}"
    writer = ar.ArrayRecordWriter(tmp, "group_size:1")
    n = 0
    try:
        for r in records:
            writer.write(r.to_bytes())
            n += 1
    except BaseException:
        writer.close()
        os.remove(tmp)
        raise
    writer.close()
    with open(tmp, "rb") as f:  # make the bytes durable before the rename publishes them
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return n


class RecordFileError(ValueError):
    """A record file that is not a complete ArrayRecord file (truncated, e.g. by a killed copy, or corrupt)."""


def file_error(path: str, e: BaseException) -> RecordFileError:
    """`e`, an ArrayRecord / Riegeli failure reading `path`, as one line naming the file."""
    first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
    return RecordFileError(f"record file {path} is truncated or corrupt ({first}); regenerate or copy it again")


class RecordReader:
    """Random access to the records of one ArrayRecord file (what grain's data source wraps).

    A truncated or corrupt file raises RecordFileError naming it, at open (its index does not read) or at
    the first record whose chunk does not."""

    def __init__(self, path: str | os.PathLike):
        from array_record.python import array_record_module as ar

        self.path = os.fspath(path)
        if not os.path.exists(self.path):
            partial = [f for f in os.listdir(os.path.dirname(os.path.abspath(self.path)) or ".")
                       if f.startswith(os.path.basename(self.path) + ".tmp-")]
            hint = f" (only an unfinished write {partial[0]!r} exists)" if partial else ""
            raise FileNotFoundError(f"no record file {self.path}{hint}")
        if os.path.isdir(self.path):
            raise IsADirectoryError(f"record file {self.path} is a directory")
        try:
            self._reader = ar.ArrayRecordReader(self.path)
        except (RuntimeError, ValueError, OSError) as e:
            raise file_error(self.path, e) from e
        if not self._reader.ok():  # a truncated file opens with 0 records and a failed status, which close raises
            try:
                self._reader.close()
            except (RuntimeError, ValueError, OSError) as e:
                raise file_error(self.path, e) from e
            raise file_error(self.path, RuntimeError("its index (the footer) does not read"))

    def __len__(self) -> int:
        return self._reader.num_records()

    def raw(self, index: int) -> bytes:
        try:
            return self._reader.read([index])[0]
        except (RuntimeError, ValueError, OSError) as e:
            raise file_error(self.path, e) from e

    def __getitem__(self, index: int) -> Record:
        try:
            return Record.from_bytes(self.raw(index))
        except InvalidRecordError as e:
            raise InvalidRecordError(f"{self.path}[{index}]: {e}") from e

    def close(self):
        self._reader.close()


def read_records(path: str | os.PathLike, *, skip_invalid: bool = False,
                 require_dialogue: bool = False, counter: dict | None = None) -> Iterator[Record]:
    """Yields the records of a file in order.

    With skip_invalid, records that fail to decode or validate are logged with their name and
    counted in `counter['invalid']` instead of stopping the run.
    """
    reader = RecordReader(path)
    try:
        for i in range(len(reader)):
            try:
                rec = reader[i]
                if skip_invalid:
                    rec.validate(require_dialogue=require_dialogue)
            except InvalidRecordError as e:
                if not skip_invalid:
                    raise
                log.warning("skipping invalid record: %s", e)
                if counter is not None:
                    counter["invalid"] = counter.get("invalid", 0) + 1
                continue
            yield rec
    finally:
        reader.close()


def encode_image(img: Image.Image, fmt: str = "PNG") -> bytes:
    buf = io.BytesIO()
    img.save(buf, format=fmt)
    return buf.getvalue()


def export_jsonl(records: Iterable[Record], out_dir: str | os.PathLike) -> int:
    """Exports records to `out_dir/records.jsonl` plus one image file each, for people to inspect."""
    import json

    out_dir = os.fspath(out_dir)
    os.makedirs(os.path.join(out_dir, "images"), exist_ok=True)
    remove_stale_temps(os.path.join(out_dir, "records.jsonl"))
    tmp = os.path.join(out_dir, f"records.jsonl.tmp-{os.getpid()}")
    n = 0
    with open(tmp, "w") as f:
        for r in records:
            ext = "jpg" if r.image[:2] == b"\xff\xd8" else "png"
            fname = f"images/{r.source}_{r.image_id}.{ext}".replace(os.sep, "_").replace("images_", "images/", 1)
            with open(os.path.join(out_dir, fname), "wb") as g:
                g.write(r.image)
            f.write(json.dumps({
                "image": fname, "width": r.width, "height": r.height, "image_id": r.image_id,
                "boxes": r.boxes.round(2).tolist(), "labels": r.labels, "target": r.target,
                "request": r.request, "turns": r.turns, "caption": r.caption, "source": r.source,
                "meta": r.meta,
            }) + "\n")
            n += 1
    os.replace(tmp, os.path.join(out_dir, "records.jsonl"))
    return n
