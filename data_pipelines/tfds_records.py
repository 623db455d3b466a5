"""Records as TFDS datasets, and TFDS datasets as Records.

  python -m data_pipelines.tfds_records prepare --records data/tabletop/train.arrayrecord \\
      data/tabletop/val.arrayrecord --data_dir DIR --name tabletop
  # -> DIR/sinvig_records/tabletop/1.0.0/, read as tfds:sinvig_records/tabletop:train (and :val)

`SinvigRecordsBuilder` (TFDS name `sinvig_records`) prepares record files (a converted source, the
tabletop world's splits, self-play output) as one TFDS dataset: one BuilderConfig per prepared source
(`--name`, by default the record file's stem), one split per record file (its stem), the examples in
file order (shuffling disabled), in TFDS's ArrayRecord file format. Its features mirror `Record`:

  image        Image                  the record's encoded bytes as they are (PNG or JPEG, never re-encoded)
  width/height int32                  the ORIGINAL image size
  image_id     Text
  boxes        Sequence(BBoxFeature)  TFDS's box convention: [ymin, xmin, ymax, xmax] / (h, w, h, w),
                                      clipped into [0, 1] (a record may hold boxes up to 1 px outside)
  pixel_boxes  Tensor [N, 4] float32  the record's pixel xyxy boxes, bit for bit
  labels       Sequence(Text)         per-box labels (may be empty)
  target       int32                  index into boxes, -1 when unlabeled
  request      Text
  turns        Sequence({question: Text, answer: Text})  the dialogue, oldest first
  caption      Text
  source       Text
  meta         Text                   the meta dict as JSON

Why both box features: a float32 fraction of the image size cannot hold every float32 pixel coordinate
(`bbox_to_xyxy(xyxy_to_bbox(b))` is within a float32 rounding of `b`, not always equal to it) nor the
pixel of slack outside the image the record format allows. `pixel_boxes` keeps the records exact, so a
TFDS copy of a file trains on the same batches as the file; `boxes` is what TFDS tools read.

TensorFlow is not needed, to write or to read. TFDS 4.9.10 serialises examples with its own copy of the
tf.train.Example protos and stores an image given as bytes as it is (only an image given as a numpy array
would need TensorFlow to encode it: never done here). Reading is `tfds.data_source` (ArrayRecord random
access) with image decoding skipped, so the bytes come back as they were written. A catalog dataset is
opened from its prepared files (`NAME/CONFIG:VERSION`), never through its builder's code, which for
some datasets (coco_captions) needs TensorFlow just to be constructed.

`TfdsRecords` opens one split of a prepared TFDS dataset (the input pipeline's `tfds:NAME[/CONFIG]:SPLIT`
mixture keys) and maps each element to a Record through the adapter of its dataset (`ADAPTERS`):
`sinvig_records` (exact), `ref_coco` (Guesser data: the image's referred object as the target, its
referring expressions as the request and its variants) and `coco_captions` (caption-only records).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import io
import json
import os
import re
import sys
import tempfile
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import msgpack
import numpy as np
import tensorflow_datasets as tfds
from etils import epath
from PIL import Image

from data_pipelines import records as rec_lib
from sinvig_jax.fingerprint import file_fingerprint

BUILDER_NAME = "sinvig_records"
KEY_PREFIX = "tfds:"  # a mixture key that names a TFDS split: tfds:NAME[/CONFIG]:SPLIT
_NAME_RE = re.compile(r"[a-z][a-z0-9_]*")  # what TFDS accepts as a dataset or config name
_SPLIT_RE = re.compile(r"\w+")  # a split name (a prepared record file's stem); '-' would break TFDS's file names


class TfdsSourceError(ValueError):
    """A TFDS mixture key that names no prepared dataset, config or split (the message says which)."""


# -- boxes ---------------------------------------------------------------------------------------


def xyxy_to_bbox(boxes: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pixel xyxy boxes [N, 4] -> TFDS's float32 [ymin, xmin, ymax, xmax] fractions of the image,
    clipped into [0, 1] (computed in float64, rounded once)."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    rel = b[:, [1, 0, 3, 2]] / np.asarray([height, width, height, width], np.float64)
    return np.clip(rel, 0.0, 1.0).astype(np.float32)


def bbox_to_xyxy(bboxes: np.ndarray, width: int, height: int) -> np.ndarray:
    """TFDS [ymin, xmin, ymax, xmax] fractions [N, 4] -> float32 pixel xyxy boxes of a width x height
    image (computed in float64, rounded once): the inverse of `xyxy_to_bbox` within a float32 rounding
    for boxes inside the image."""
    rel = np.asarray(bboxes, np.float64).reshape(-1, 4)
    return (rel[:, [1, 0, 3, 2]] * np.asarray([width, height, width, height], np.float64)).astype(np.float32)


# -- the records builder ---------------------------------------------------------------------------


def record_features() -> tfds.features.FeaturesDict:
    """The `sinvig_records` features (module docstring)."""
    text = tfds.features.Text
    return tfds.features.FeaturesDict({
        "image": tfds.features.Image(),
        "width": np.int32,
        "height": np.int32,
        "image_id": text(),
        "boxes": tfds.features.Sequence(tfds.features.BBoxFeature()),
        "pixel_boxes": tfds.features.Tensor(shape=(None, 4), dtype=np.float32),
        "labels": tfds.features.Sequence(text()),
        "target": np.int32,
        "request": text(),
        "turns": tfds.features.Sequence({"question": text(), "answer": text()}),
        "caption": text(),
        "source": text(),
        "meta": text(),
    })


def _meta_json(record: rec_lib.Record) -> str:
    """record.meta as JSON; InvalidRecordError (naming the record) unless JSON gives back exactly what
    the record file would (int keys, bytes or NaN would come back as something else)."""
    try:
        text = json.dumps(record.meta, ensure_ascii=False, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise rec_lib.InvalidRecordError(f"record {record.name}: meta is not JSON ({e})") from e
    as_stored = msgpack.unpackb(msgpack.packb(record.meta, use_bin_type=True), raw=False)
    if json.loads(text) != as_stored:
        raise rec_lib.InvalidRecordError(f"record {record.name}: meta does not survive JSON (non-string keys?): "
                                         f"{text[:200]}")
    return text


def record_to_example(record: rec_lib.Record) -> dict[str, Any]:
    """A Record as a `sinvig_records` example; InvalidRecordError (naming the record) for boxes a
    BBoxFeature cannot hold (non-finite or inverted) or meta that is not JSON."""
    b = record.boxes
    if not np.all(np.isfinite(b)):
        raise rec_lib.InvalidRecordError(f"record {record.name}: non-finite box coordinates")
    if len(b) and (np.any(b[:, 2] < b[:, 0]) or np.any(b[:, 3] < b[:, 1])):
        i = int(np.argmax((b[:, 2] < b[:, 0]) | (b[:, 3] < b[:, 1])))
        raise rec_lib.InvalidRecordError(f"record {record.name}: inverted box {i}: {b[i].tolist()}")
    if record.width <= 0 or record.height <= 0:
        raise rec_lib.InvalidRecordError(f"record {record.name}: non-positive image size "
                                         f"{record.width}x{record.height}")
    return {
        "image": record.image,
        "width": record.width,
        "height": record.height,
        "image_id": record.image_id,
        "boxes": list(xyxy_to_bbox(b, record.width, record.height)),
        "pixel_boxes": b.astype(np.float32),
        "labels": list(record.labels),
        "target": record.target,
        "request": record.request,
        "turns": [{"question": q, "answer": a} for q, a in record.turns],
        "caption": record.caption,
        "source": record.source,
        "meta": _meta_json(record),
    }


class SinvigRecordsBuilder(tfds.core.GeneratorBasedBuilder, skip_registration=True):
    """Record files as a TFDS dataset: `config` names the source, `files` maps split -> record file."""

    name = BUILDER_NAME
    VERSION = tfds.core.Version("1.0.0")
    RELEASE_NOTES = {"1.0.0": "Record fields as typed features, boxes both as BBoxFeature and exact pixels."}
    # TFDS 4.9.10 computes code_path with `importlib_resources`, a dependency it declares for Python < 3.9
    # only (tensorflow/datasets#11212), for every builder defined in a package: give it the path instead.
    code_path = epath.Path(__file__)
    pkg_dir_path = epath.Path(os.path.dirname(os.path.abspath(__file__)))

    def __init__(self, *, files: Mapping[str, str] | None = None, **kwargs):
        self._files = dict(files or {})
        super().__init__(**kwargs)

    def _info(self) -> tfds.core.DatasetInfo:
        return tfds.core.DatasetInfo(
            builder=self,
            description="sinvig_jax Records (data_pipelines/records.py) as typed features; one split per "
                        "record file, in file order.",
            features=record_features(),
            disable_shuffling=True,  # element i of a split is record i of its file
        )

    def _split_generators(self, dl_manager):
        if not self._files:
            raise ValueError(f"{BUILDER_NAME}: no record files to prepare (files={{split: path}})")
        return {split: self._generate_examples(path) for split, path in self._files.items()}

    def _generate_examples(self, path: str):
        for i, record in enumerate(rec_lib.read_records(path)):
            try:
                yield i, record_to_example(record)
            except rec_lib.InvalidRecordError as e:
                raise rec_lib.InvalidRecordError(f"{path}[{i}]: {e}") from e


def prepare(record_files: Sequence[str | os.PathLike], data_dir: str | os.PathLike, name: str | None = None,
            *, overwrite: bool = False) -> str:
    """Prepares record files as `sinvig_records/<name>` in data_dir, one split per file (its stem);
    returns the dataset's directory. `name` defaults to the stem of the only file. An existing dataset
    of that name is an error unless `overwrite` (TFDS would otherwise keep the old one silently), which
    prepares the new one beside it and swaps it in once complete. A failed prepare leaves nothing (TFDS
    writes into an `incomplete.*` folder and renames it when done)."""
    files: dict[str, str] = {}
    for f in map(os.fspath, record_files):
        split = os.path.basename(f).removesuffix(".arrayrecord")
        if not _SPLIT_RE.fullmatch(split):
            raise ValueError(f"{f}: the split would be named {split!r}; a split name is letters, digits "
                             "and '_' (rename the file)")
        if split in files:
            raise ValueError(f"{f} and {files[split]} would both be split {split!r}")
        if not os.path.isfile(f):
            raise FileNotFoundError(f"no record file {f}")
        files[split] = f
    if not files:
        raise ValueError("no record files to prepare")
    if name is None:
        if len(files) > 1:
            raise ValueError("several record files: name the dataset (--name)")
        name = next(iter(files))
    if not _NAME_RE.fullmatch(name):
        raise ValueError(f"dataset name {name!r}: TFDS wants lower-case letters, digits and '_', "
                         "starting with a letter")
    config = tfds.core.BuilderConfig(name=name, description=f"record files {sorted(files)}")
    data_dir = os.fspath(data_dir)
    out = os.path.join(data_dir, BUILDER_NAME, name, str(SinvigRecordsBuilder.VERSION))
    if os.path.exists(out) and not overwrite:
        raise FileExistsError(f"{out} exists: TFDS dataset {BUILDER_NAME}/{name} is prepared already "
                              "(--overwrite replaces it)")
    os.makedirs(data_dir, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f".{BUILDER_NAME}-", dir=data_dir) as tmp:
        builder = SinvigRecordsBuilder(files=files, config=config, data_dir=os.path.join(tmp, "data"),
                                       file_format="array_record")
        # nothing is downloaded: TFDS's download folder stays in tmp
        builder.download_and_prepare(download_dir=os.path.join(tmp, "downloads"))
        os.makedirs(os.path.dirname(out), exist_ok=True)
        old = os.path.join(tmp, "old")
        if os.path.exists(out):
            os.replace(out, old)  # removed with tmp
        os.replace(os.fspath(builder.data_dir), out)
    return out


# -- TFDS elements -> Records ----------------------------------------------------------------------


def _text(v) -> str:
    return v.decode("utf-8") if isinstance(v, bytes) else str(v)


def _image_size(data: bytes, where: str) -> tuple[int, int]:
    try:
        return Image.open(io.BytesIO(data)).size  # the header only
    except Exception as e:
        raise rec_lib.InvalidRecordError(f"{where}: image does not decode ({e})") from e


def records_example_to_record(ex: Mapping[str, Any], source: str = "") -> rec_lib.Record:
    """A `sinvig_records` element (image not decoded) -> the Record it was prepared from, exactly."""
    try:
        meta = json.loads(_text(ex["meta"]))
    except json.JSONDecodeError as e:
        raise rec_lib.InvalidRecordError(f"meta is not JSON ({e})") from e
    turns = ex["turns"]
    return rec_lib.Record(
        image=bytes(ex["image"]), width=int(ex["width"]), height=int(ex["height"]),
        image_id=_text(ex["image_id"]), boxes=np.asarray(ex["pixel_boxes"], np.float32).reshape(-1, 4),
        labels=[_text(x) for x in ex["labels"]], target=int(ex["target"]), request=_text(ex["request"]),
        turns=list(zip(map(_text, turns["question"]), map(_text, turns["answer"]), strict=True)),
        caption=_text(ex["caption"]), source=_text(ex["source"]), meta=meta)


def ref_coco_to_record(ex: Mapping[str, Any], source: str = "ref_coco") -> rec_lib.Record:
    """A `ref_coco` element (one COCO image, its annotations and referred objects) -> a Guesser Record:
    boxes = every COCO annotation (pixel xyxy, the element's order), target = the first referred object's
    annotation (`gt_box_index`), request = its first referring expression, and all its expressions as
    `meta["variants"]` (the pipeline draws one per example). Labels stay empty: the dataset holds COCO
    category ids, not names. Further referred objects of the image are not targets (one record per
    element keeps the source's random access)."""
    image_id = str(int(ex["image/id"]))
    where = f"{source} image {image_id}"
    data = bytes(ex["image"])
    w, h = _image_size(data, where)
    objects = ex["objects"]
    if not len(objects["gt_box_index"]):
        raise rec_lib.InvalidRecordError(f"{where}: no referred object")
    target = int(objects["gt_box_index"][0])
    refexps = [_text(s) for s in objects["refexp"]["raw"][0]]
    boxes = bbox_to_xyxy(np.asarray(ex["coco_annotations"]["bbox"], np.float32), w, h)
    meta: dict[str, Any] = {"coco_ann_id": int(objects["id"][0]),
                            "refexp_ids": [int(i) for i in objects["refexp"]["refexp_id"][0]]}
    if len(refexps) > 1:
        meta["variants"] = [{"variant": f"refexp_{k}", "request": r, "turns": []} for k, r in enumerate(refexps)]
    return rec_lib.Record(image=data, width=w, height=h, image_id=image_id, boxes=boxes, target=target,
                          request=refexps[0] if refexps else "", source=source, meta=meta)


def coco_captions_to_record(ex: Mapping[str, Any], source: str = "coco_captions") -> rec_lib.Record:
    """A `coco_captions` element -> a caption-only Record (no target, no request): caption = the first
    caption, all of them in `meta["captions"]`, boxes = the COCO objects (pixel xyxy), labels empty."""
    image_id = str(int(ex["image/id"]))
    data = bytes(ex["image"])
    w, h = _image_size(data, f"{source} image {image_id}")
    captions = [_text(t) for t in ex["captions"]["text"]]
    boxes = bbox_to_xyxy(np.asarray(ex["objects"]["bbox"], np.float32), w, h)
    return rec_lib.Record(image=data, width=w, height=h, image_id=image_id, boxes=boxes,
                          caption=captions[0] if captions else "", source=source,
                          meta={"captions": captions, "image/filename": _text(ex["image/filename"])})


@dataclasses.dataclass(frozen=True)
class Adapter:
    """How one TFDS dataset's elements become Records: `to_record(element, source)` (raises
    InvalidRecordError for an element that makes no record) and the features left undecoded."""

    to_record: Callable[[Mapping[str, Any], str], rec_lib.Record]
    decoders: Mapping[str, Any]


class _KeepBytes(tfds.decode.SkipDecoding):
    """SkipDecoding that also forwards a Sequence of images (4.9.10's numpy path lacks it there)."""

    def decode_batch_example_np(self, serialized_example):
        return serialized_example


def _skip() -> Any:
    return _KeepBytes()


ADAPTERS: dict[str, Callable[[], Adapter]] = {
    BUILDER_NAME: lambda: Adapter(records_example_to_record, {"image": _skip()}),
    "ref_coco": lambda: Adapter(ref_coco_to_record, {"image": _skip(), "objects": {"mask": _skip()}}),
    "coco_captions": lambda: Adapter(coco_captions_to_record, {"image": _skip()}),
}


# -- reading ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TfdsKey:
    """A parsed `tfds:NAME[/CONFIG]:SPLIT` (SPLIT may be a TFDS slice such as `train[:100]`)."""

    name: str
    config: str | None
    split: str

    @classmethod
    def parse(cls, key: str) -> TfdsKey:
        rest = key.removeprefix(KEY_PREFIX)
        dataset, sep, split = rest.partition(":")
        name, _, config = dataset.partition("/")
        if (not key.startswith(KEY_PREFIX) or not sep or not split or not _NAME_RE.fullmatch(name)
                or (config and not re.fullmatch(r"[\w.-]+", config))):
            raise TfdsSourceError(f"{key!r} is not a TFDS key: expected {KEY_PREFIX}NAME[/CONFIG]:SPLIT, e.g. "
                                  f"{KEY_PREFIX}{BUILDER_NAME}/tabletop:train or "
                                  f"{KEY_PREFIX}ref_coco/refcoco_unc:train")
        return cls(name, config or None, split)

    @property
    def dataset(self) -> str:
        return self.name + (f"/{self.config}" if self.config else "")

    def __str__(self) -> str:
        return f"{KEY_PREFIX}{self.dataset}:{self.split}"


def default_data_dir() -> str:
    """TFDS's own default data dir ($TFDS_DATA_DIR, else ~/tensorflow_datasets)."""
    return os.fspath(tfds.core.constants.DATA_DIR)


def _subdirs(path: str) -> list[str]:
    return sorted(d for d in os.listdir(path) if os.path.isdir(os.path.join(path, d)) and not d.startswith("."))


def _versions(path: str) -> list[str]:
    """The prepared versions in a dataset (or config) folder, oldest first."""
    found = [d for d in _subdirs(path) if tfds.core.Version.is_valid(d)
             and os.path.exists(os.path.join(path, d, "dataset_info.json"))]
    return sorted(found, key=tfds.core.Version)


def locate(key: TfdsKey, data_dir: str) -> tuple[str | None, str]:
    """(config, latest prepared version) of `key` in data_dir; TfdsSourceError naming what is missing
    and what is there instead."""
    if not os.path.isdir(data_dir):
        raise TfdsSourceError(f"{key}: TFDS data dir {data_dir} does not exist (set data.tfds_data_dir to "
                              f"where the dataset was prepared: python -m data_pipelines.tfds_records prepare ...)")
    root = os.path.join(data_dir, key.name)
    if not os.path.isdir(root):
        raise TfdsSourceError(f"{key}: no TFDS dataset {key.name!r} in {data_dir} (prepared there: "
                              f"{', '.join(_subdirs(data_dir)) or 'none'})")
    config = key.config
    if config is None:
        versions = _versions(root)
        if versions:
            return None, versions[-1]
        configs = [c for c in _subdirs(root) if _versions(os.path.join(root, c))]
        if len(configs) != 1:
            raise TfdsSourceError(f"{key}: dataset {key.name!r} in {data_dir} has configs "
                                  f"{configs or 'none prepared'}: name one ({KEY_PREFIX}{key.name}/CONFIG:{key.split})")
        config = configs[0]
    folder = os.path.join(root, config)
    versions = _versions(folder) if os.path.isdir(folder) else []
    if not versions:
        there = [c for c in _subdirs(root) if _versions(os.path.join(root, c))]
        raise TfdsSourceError(f"{key}: no prepared config {config!r} of {key.name!r} in {data_dir} "
                              f"(prepared configs: {', '.join(there) or 'none'})")
    return config, versions[-1]


class TfdsRecords:
    """Random access to one split of a prepared TFDS dataset as Records: `tfds.data_source` (ArrayRecord,
    no TensorFlow) and the dataset's adapter. Opens lazily again after pickling (grain workers).

    Like `records.RecordReader`: `len`, `raw(i)` (the element; a read failure is a RecordFileError
    naming the key), `decode(raw)` (the Record; InvalidRecordError), `reader[i]` (both, the error naming
    `key[i]`), `close()`; `files` lists the split's files and `entry(n)` fingerprints them."""

    def __init__(self, key: str, data_dir: str | None = None):
        self.key = TfdsKey.parse(key)
        self.data_dir = os.fspath(data_dir) if data_dir else default_data_dir()
        self.config, self.version = locate(self.key, self.data_dir)
        if self.key.name not in ADAPTERS:
            raise TfdsSourceError(f"{self.key}: no adapter from TFDS dataset {self.key.name!r} to Records "
                                  f"(data_pipelines/tfds_records.py ADAPTERS: {', '.join(sorted(ADAPTERS))})")
        self.source = self.key.name + (f"/{self.config}" if self.config else "")
        self._ds = None
        ds = self._open()
        self._len = len(ds)
        base = re.match(r"\w+", self.key.split)
        info = ds.dataset_info.splits[base.group(0)] if base else None
        self.files = [os.fspath(p) for p in info.filepaths] if info is not None else []

    def _open(self):
        if self._ds is None:
            name = f"{self.source}:{self.version}"  # from its files: never the builder's code
            try:
                self._ds = tfds.data_source(name, split=self.key.split, data_dir=self.data_dir, download=False,
                                            decoders=dict(ADAPTERS[self.key.name]().decoders), try_gcs=False)
            except ValueError as e:  # unknown split (TFDS lists the splits), bad slice
                raise TfdsSourceError(f"{self.key} in {self.data_dir}: {str(e).splitlines()[0][:300]}") from e
            self._adapter = ADAPTERS[self.key.name]()
        return self._ds

    def __len__(self) -> int:
        return self._len

    def raw(self, index: int) -> Any:
        try:
            return self._open()[index]
        except (RuntimeError, OSError) as e:  # a shard that does not read (Riegeli)
            raise rec_lib.file_error(f"{self.key} ({self.data_dir})", e) from e

    def decode(self, element: Any) -> rec_lib.Record:
        self._open()
        try:
            return self._adapter.to_record(element, self.source)
        except rec_lib.InvalidRecordError:
            raise
        except (KeyError, IndexError, TypeError, ValueError) as e:
            raise rec_lib.InvalidRecordError(f"malformed {self.key.name} element ({type(e).__name__}: {e})") from e

    def __getitem__(self, index: int) -> rec_lib.Record:
        try:
            return self.decode(self.raw(index))
        except rec_lib.InvalidRecordError as e:
            raise rec_lib.InvalidRecordError(f"{self.key}[{index}]: {e}") from e

    def entry(self, records: int) -> dict[str, Any]:
        """What a resumable training state records of this source (like `input_pipeline.file_entry`):
        the record count, the split's bytes on disk and a fingerprint of its files."""
        h = hashlib.sha256(str(self.key).encode())
        for f in self.files:
            h.update(file_fingerprint(f).encode())
        return {"records": int(records), "bytes": sum(os.path.getsize(f) for f in self.files),
                "sample_sha256": h.hexdigest()}

    def close(self):
        self._ds = None

    def __getstate__(self):
        return {k: (None if k == "_ds" else v) for k, v in self.__dict__.items() if k != "_adapter"}

    def __str__(self) -> str:
        return f"{self.key} ({self.data_dir})"


# -- CLI -------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m data_pipelines.tfds_records", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    q = sub.add_parser("prepare", help="prepare record files as a TFDS dataset (sinvig_records/NAME)")
    q.add_argument("--records", nargs="+", required=True, help="FILE.arrayrecord ...: one split each (its stem)")
    q.add_argument("--data_dir", required=True, help="the TFDS data dir to prepare into")
    q.add_argument("--name", default=None, help="the dataset's config name (default: the only file's stem)")
    q.add_argument("--overwrite", action="store_true", help="replace a dataset of that name")
    a = p.parse_args(argv)
    try:
        out = prepare(a.records, a.data_dir, a.name, overwrite=a.overwrite)
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    config = os.path.basename(os.path.dirname(out))
    for split in (os.path.basename(f).removesuffix(".arrayrecord") for f in a.records):
        print(f"{KEY_PREFIX}{BUILDER_NAME}/{config}:{split}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
