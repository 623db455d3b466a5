"""SA-1B (Segment Anything 1B) -> unlabeled Records (boxes, target -1, no text): a self-play image pool.

Layout as downloaded (ai.meta.com/datasets/segment-anything-downloads): tar shards `sa_000000.tar` ...,
each holding pairs `sa_<id>.jpg` + `sa_<id>.json`; extracted, the same pairs sit in a directory. A JSON is
`{"image": {"image_id", "width", "height", "file_name"}, "annotations": [{"id", "bbox": [x, y, w, h]
(XYWH pixels), "area", "segmentation": {RLE}, "predicted_iou", "stability_score", "crop_box",
"point_coords"}]}`. Only the boxes are read (the masks' bounding boxes); the RLE masks are not decoded.

A PATH is a tar shard, a directory of pairs, or a directory of tar shards and/or such directories (one
level down, e.g. one directory per extracted shard); a glob expands to those. Each tar shard or pair
directory is a *unit*, units go in name order and images within a unit by image id, which gives every
image a stable index: what `--shard` / `--num_shards` and a resumed run rely on. Reading streams one unit
at a time: a directory's file list or a tar's member table (names and offsets, from its headers) is what
is held, never the images or JSONs of more than one image.

SA-1B masks have no class names, so every box gets the label `LABEL` ("object"): the prompts and the
detection task need a non-empty label, and "object" is what the Oracle may say of any of them.

Filters (`BoxFilters`, defaults in one place; `add_filter_flags` turns each field into a CLI flag) keep
the boxes a self-play target can be: SAM's automatic masks include tiny parts, whole-scene backgrounds
and near-copies of one object at several granularities. In order: a box's area as a fraction of the
image in [min_area_frac, max_area_frac]; predicted_iou >= min_predicted_iou and stability_score >=
min_stability_score (SAM's automatic mask generator's own thresholds, 0.88 and 0.95); ranked largest
first (`rank="area"`) or by predicted_iou x stability_score (`rank="score"`), ties by annotation id; a box
whose IoU with one ranked before it exceeds max_overlap_iou is a near-duplicate and dropped (a box merely
inside a larger one is kept: a cup on a table lies inside the table's box); then the first max_boxes.
Images left with no box are rejected as `no_boxes`. `max_side` > 0 downsizes larger images (JPEG,
quality 90, boxes scaled with them): SA-1B's ~1500 x 2250 images are 3x the pixels a 512 px model reads.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import io
import json
import logging
import os
import re
import tarfile
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np
from PIL import Image

from data_pipelines._common import (
    BAD_ANNOTATION,
    MISSING_IMAGE,
    NO_BOXES,
    ConversionStats,
    ImageStore,
    RejectedError,
    box_iou,
    check_size,
    xywh_to_xyxy,
)
from data_pipelines.records import Record

log = logging.getLogger(__name__)

SOURCE = "sa1b"
LABEL = "object"  # SA-1B's masks are class-agnostic
_NAME = re.compile(r"sa_(\d+)$")


@dataclasses.dataclass(frozen=True)
class BoxFilters:
    """Which of an image's SA-1B masks become self-play boxes (see the module docstring)."""

    min_area_frac: float = 0.01  # ~51 x 51 px of a 512 px image: smaller is a part, not a thing to ask for
    max_area_frac: float = 0.5  # larger is background (sky, floor, wall) or the whole scene
    min_predicted_iou: float = 0.88  # SAM's automatic mask generator: pred_iou_thresh
    min_stability_score: float = 0.95  # ... and stability_score_thresh
    max_overlap_iou: float = 0.7  # a box this close to one ranked before it is the same object again
    max_boxes: int = 20  # per image, after the other filters
    rank: str = "area"  # "area" (largest first) | "score" (predicted_iou x stability_score first)
    max_side: int = 0  # > 0: images larger than this (longest side, px) are downsized to it

    def __post_init__(self):
        if self.rank not in ("area", "score"):
            raise ValueError(f"sa1b filters: rank must be 'area' or 'score', got {self.rank!r}")
        if not 0 <= self.min_area_frac <= self.max_area_frac <= 1:
            raise ValueError(f"sa1b filters: need 0 <= min_area_frac ({self.min_area_frac}) <= max_area_frac "
                             f"({self.max_area_frac}) <= 1")
        if self.max_boxes < 1 or self.max_side < 0:
            raise ValueError(f"sa1b filters: max_boxes must be >= 1 and max_side >= 0, got {self.max_boxes}, "
                             f"{self.max_side}")

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_FLAG_HELP = {
    "min_area_frac": "smallest box area, as a fraction of the image",
    "max_area_frac": "largest box area, as a fraction of the image",
    "min_predicted_iou": "lowest SAM predicted_iou kept",
    "min_stability_score": "lowest SAM stability_score kept",
    "max_overlap_iou": "drop a box whose IoU with a better-ranked one exceeds this",
    "max_boxes": "boxes kept per image",
    "rank": "box order before the cut: area (largest first) or score",
    "max_side": "downsize images whose longest side exceeds this many px (0 = keep)",
}


def add_filter_flags(parser: argparse.ArgumentParser, prefix: str = "--sa1b-", sep: str = "-") -> None:
    """One flag per `BoxFilters` field (`{prefix}min{sep}area{sep}frac`, ...), defaulting to the field's
    default; `filters_from_args` reads them back."""
    group = parser.add_argument_group("SA-1B box filters")
    for f in dataclasses.fields(BoxFilters):
        flag = prefix + f.name.replace("_", sep)
        kind = {"float": float, "int": int, "str": str}[f.type if isinstance(f.type, str) else f.type.__name__]
        extra = {"choices": ("area", "score")} if f.name == "rank" else {}
        group.add_argument(flag, dest=f"sa1b_{f.name}", type=kind, default=f.default,
                           help=f"{_FLAG_HELP[f.name]} (default {f.default})", **extra)


def filters_from_args(args: argparse.Namespace) -> BoxFilters:
    return BoxFilters(**{f.name: getattr(args, f"sa1b_{f.name}") for f in dataclasses.fields(BoxFilters)})


def select_boxes(anns: list[dict[str, Any]], width: int, height: int, filters: BoxFilters) -> list[dict[str, Any]]:
    """The annotations whose boxes pass `filters`, in rank order (see the module docstring)."""
    image_area = float(width) * float(height)
    cand = []
    for a in anns:
        x, y, w, h = (float(v) for v in a["bbox"])
        if w <= 0 or h <= 0:
            continue
        frac = w * h / image_area
        if not filters.min_area_frac <= frac <= filters.max_area_frac:
            continue
        iou, stab = float(a["predicted_iou"]), float(a["stability_score"])
        if iou < filters.min_predicted_iou or stab < filters.min_stability_score:
            continue
        key = -w * h if filters.rank == "area" else -iou * stab
        cand.append((key, int(a["id"]), a))
    cand.sort(key=lambda t: (t[0], t[1]))
    kept: list[dict[str, Any]] = []
    boxes: list[np.ndarray] = []
    for _, _, a in cand:
        box = xywh_to_xyxy(a["bbox"])[0]
        if boxes and float(box_iou(np.stack(boxes), box).max()) > filters.max_overlap_iou:
            continue
        kept.append(a)
        boxes.append(box)
        if len(kept) == filters.max_boxes:
            break
    return kept


# -- units: tar shards and directories of pairs ------------------------------------------------------


def _image_key(stem: str) -> tuple[int, str]:
    m = _NAME.match(stem)
    return (int(m.group(1)), stem) if m else (1 << 62, stem)


def _stem(name: str) -> str:
    return os.path.splitext(os.path.basename(name))[0]


@dataclasses.dataclass(frozen=True)
class Unit:
    """One tar shard or one directory of `sa_<id>.{jpg,json}` pairs."""

    path: str
    is_tar: bool

    @property
    def key(self) -> str:
        """What identifies the unit's content cheaply: its path and size (a tar) or path (a directory,
        whose listing is its count)."""
        return f"{self.path}:{os.path.getsize(self.path)}" if self.is_tar else self.path


def find_units(paths: Iterable[str]) -> list[Unit]:
    """The units of PATHs (tars, pair directories, directories of those, globs), each path's in name
    order; raises FileNotFoundError naming a PATH that holds none."""
    units: list[Unit] = []
    for spec in paths:
        matches = sorted(glob.glob(spec)) if glob.has_magic(spec) else [spec]
        found: list[Unit] = []
        for p in matches:
            if os.path.isfile(p):
                if not p.endswith(".tar"):
                    raise ValueError(f"sa1b: {p} is not a tar shard (sa_NNNNNN.tar) or a directory")
                found.append(Unit(p, True))
            elif os.path.isdir(p):
                found.extend(_dir_units(p))
        if not found:
            raise FileNotFoundError(f"sa1b: {spec} holds no SA-1B tar shard and no sa_<id>.json file")
        units.extend(found)
    seen: set[str] = set()
    for u in units:
        if u.path in seen:
            raise ValueError(f"sa1b: {u.path} is given twice")
        seen.add(u.path)
    return units


def _dir_units(d: str) -> list[Unit]:
    names = sorted(os.listdir(d))
    out = [Unit(d, False)] if any(n.startswith("sa_") and n.endswith(".json") for n in names) else []
    for n in names:
        p = os.path.join(d, n)
        if n.endswith(".tar") and os.path.isfile(p):
            out.append(Unit(p, True))
        elif os.path.isdir(p) and any(m.startswith("sa_") and m.endswith(".json") for m in os.listdir(p)):
            out.append(Unit(p, False))
    return out


class UnitIndex:
    """One unit's images in index order: their stems, and for a tar the (offset, size) of each member."""

    def __init__(self, unit: Unit):
        self.unit = unit
        self._members: dict[str, dict[str, tuple[int, int]]] = {}
        if unit.is_tar:
            try:
                with tarfile.open(unit.path, "r:") as tar:
                    for m in tar:  # headers only: tarfile seeks past each member's data
                        ext = os.path.splitext(m.name)[1].lower()
                        if m.isfile() and ext in (".json", ".jpg", ".jpeg"):
                            kind = "json" if ext == ".json" else "jpg"
                            self._members.setdefault(_stem(m.name), {})[kind] = (m.offset_data, m.size)
            except (tarfile.TarError, OSError) as e:
                raise ValueError(f"sa1b: tar shard {unit.path} does not read ({type(e).__name__}: {e})") from e
            stems = [s for s, kinds in self._members.items() if "json" in kinds]
        else:
            stems = [n[:-5] for n in os.listdir(unit.path) if n.endswith(".json")]
        self.stems = sorted(stems, key=_image_key)
        self._file = open(unit.path, "rb") if unit.is_tar else None

    def __len__(self) -> int:
        return len(self.stems)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()

    def where(self, stem: str) -> str:
        return f"{self.unit.path}:{stem}" if self.unit.is_tar else os.path.join(self.unit.path, stem)

    def read(self, stem: str, kind: str) -> bytes | None:
        """The bytes of `stem`'s json or jpg, None when the unit has no such file."""
        if self._file is not None:
            at = self._members.get(stem, {}).get(kind)
            if at is None:
                return None
            self._file.seek(at[0])
            return self._file.read(at[1])
        path = os.path.join(self.unit.path, f"{stem}.{kind}")
        if not os.path.isfile(path):
            return None
        with open(path, "rb") as f:
            return f.read()


# -- records -----------------------------------------------------------------------------------------


def build_record(index: UnitIndex, stem: str, filters: BoxFilters, images: ImageStore) -> Record:
    """The Record of one image; raises RejectedError (or a malformed-annotation error) when it has none."""
    name = f"{SOURCE}:{stem}"
    raw = index.read(stem, "json")
    try:
        meta = json.loads(raw)
        info, anns = meta["image"], meta["annotations"]
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError, KeyError) as e:
        raise RejectedError(BAD_ANNOTATION, f"record {name}: {index.where(stem)}.json is not an SA-1B "
                                            f"annotation ({type(e).__name__}: {e})") from e
    chosen = select_boxes(anns, info["width"], info["height"], filters)
    if not chosen:
        raise RejectedError(NO_BOXES, f"record {name}: none of its {len(anns)} masks passes the box filters")
    jpg = index.read(stem, "jpg")
    if jpg is None:
        raise RejectedError(MISSING_IMAGE, f"record {name}: no {stem}.jpg beside {index.where(stem)}.json")
    data, w, h = images.from_bytes(jpg, f"record {name}: image {index.where(stem)}.jpg")
    check_size(name, info["width"], info["height"], w, h)
    boxes = xywh_to_xyxy([a["bbox"] for a in chosen])
    extra: dict[str, Any] = {}
    if filters.max_side and max(w, h) > filters.max_side:
        data, (w2, h2) = _downsize(data, filters.max_side)
        boxes = boxes * np.array([w2 / w, h2 / h, w2 / w, h2 / h], np.float32)
        extra = {"original_size": [w, h]}
        w, h = w2, h2
    return Record(image=data, width=w, height=h, image_id=stem, boxes=boxes, labels=[LABEL] * len(chosen),
                  target=-1, source=SOURCE,
                  meta={"global_image_id": f"sa1b_{info.get('image_id', stem)}",
                        "file_name": info.get("file_name", f"{stem}.jpg"), "ann_ids": [int(a["id"]) for a in chosen],
                        "unit": os.path.basename(index.unit.path), **extra})


def _downsize(data: bytes, max_side: int) -> tuple[bytes, tuple[int, int]]:
    img = Image.open(io.BytesIO(data)).convert("RGB")
    s = max_side / max(img.size)
    size = (max(1, round(img.size[0] * s)), max(1, round(img.size[1] * s)))
    img = img.resize(size, Image.BILINEAR)
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=90)
    return buf.getvalue(), size


def read_sa1b(paths: str | Iterable[str], *, filters: BoxFilters | None = None, verify_images: bool = True,
              shard: int = 0, num_shards: int = 1, stats: ConversionStats | None = None) -> Iterator[Record]:
    """Yields one unlabeled Record per SA-1B image of PATHs (see the module docstring) that keeps a box;
    with `num_shards` > 1 only the images whose index is `shard` modulo `num_shards`."""
    if not 0 <= shard < num_shards:
        raise ValueError(f"shard {shard} is not in [0, num_shards {num_shards})")
    paths = [paths] if isinstance(paths, str) else list(paths)
    for _, rec in iter_indexed(find_units(paths), None, filters=filters or BoxFilters(),
                               verify_images=verify_images, stats=stats, shard=shard, num_shards=num_shards):
        if rec is not None:
            yield rec


def iter_indexed(units: list[Unit], wanted: Iterable[int] | None, *, filters: BoxFilters,
                 verify_images: bool = True, stats: ConversionStats | None = None, counts: list[int] | None = None,
                 shard: int = 0, num_shards: int = 1) -> Iterator[tuple[int, Record | None]]:
    """(index, Record or None when rejected) for each wanted index (increasing; None = every index of
    the shard), streaming unit by unit. `counts` (images per unit, if known) lets whole units that hold
    no wanted index be skipped without reading their member tables."""
    stats = stats if stats is not None else ConversionStats()
    images = ImageStore(None, verify=verify_images, cache_size=1)
    want = iter(wanted) if wanted is not None else None
    nxt = next(want, None) if want is not None else None
    start = 0
    for u, unit in enumerate(units):
        if want is not None and nxt is None:
            return
        if counts is not None and want is not None and nxt >= start + counts[u]:
            start += counts[u]
            continue
        index = UnitIndex(unit)
        try:
            if counts is not None and len(index) != counts[u]:
                raise ValueError(f"sa1b: {unit.path} now holds {len(index)} images, {counts[u]} when the pool "
                                 "was counted; the pool changed under the run (use another --out)")
            for k, stem in enumerate(index.stems):
                i = start + k
                if want is None:
                    if i % num_shards != shard:
                        continue
                elif i != nxt:
                    continue
                rec = stats.guard(f"{SOURCE}:{stem}",
                                  lambda stem=stem, index=index: build_record(index, stem, filters, images))
                yield i, rec
                if want is not None:
                    nxt = next(want, None)
                    if nxt is None:
                        return
            start += len(index)
        finally:
            index.close()
    if want is not None and nxt is not None:
        raise IndexError(f"sa1b: index {nxt} is past the pool's {start} images")
