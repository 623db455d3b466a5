"""RefCOCO / RefCOCO+ / RefCOCOg (the `refer` toolkit's `refs(<splitBy>).p` + `instances.json`) -> Records.

`refs(unc).p` (or `refs(umd).p`, `refs(google).p`) is a pickled list of refs, as lichengunc/refer's
`REFER` loads it: `{ref_id, ann_id, image_id, category_id, split: train|val|test|testA|testB|testC,
sentences: [{sent_id, sent, raw, tokens}], sent_ids, file_name}`. `instances.json` beside it is COCO style:
`images: [{id, file_name, width, height}]`, `annotations: [{id, image_id, bbox: [x, y, w, h], category_id,
iscrowd, area, segmentation}]`, `categories: [{id, name, supercategory}]`.

One Record per referring expression (sentence): request = `sent`, no turns, boxes = every annotation of
the image (xywh -> xyxy, annotation order), target = the ref's annotation, labels = category names.

The refs file is read by a restricted unpickler (`load_refs`) that builds only plain containers,
strings and numbers, so a file that would construct any other object (and so run code, as a plain
`pickle.load` would) is refused with an error naming it.
"""

from __future__ import annotations

import collections
import io
import json
import logging
import os
import pickle
from collections.abc import Iterator

from data_pipelines._common import BAD_ANNOTATION, ConversionStats, ImageStore, RejectedError, check_size, xywh_to_xyxy
from data_pipelines.records import Record

log = logging.getLogger(__name__)


class UnsafePickleError(ValueError):
    """A pickle that asks for something other than plain containers, strings and numbers."""


# What the refer toolkit's refs files hold; a pickle names these by module and name (Python 2's
# `__builtin__` arrives as `builtins`, fixed up by the unpickler).
_SAFE_BUILTINS = frozenset({"list", "dict", "tuple", "str", "int", "float", "bool"})


class _PlainUnpickler(pickle.Unpickler):
    """Builds lists, dicts, tuples, strings, numbers, booleans and None only: every global a pickle asks
    for (the door to running code: os.system, eval, any class's reduce) is refused, naming the file."""

    def __init__(self, data: bytes, path: str, **kw):
        super().__init__(io.BytesIO(data), **kw)
        self.path = path

    def find_class(self, module: str, name: str):
        if module == "builtins" and name in _SAFE_BUILTINS:
            return getattr(__import__("builtins"), name)
        raise UnsafePickleError(f"{self.path} asks to build {module}.{name}, which a refs file never holds: "
                                "refused (only lists, dicts, tuples, strings and numbers are read)")

    def persistent_load(self, pid):
        raise UnsafePickleError(f"{self.path} holds a persistent reference, which a refs file never holds: refused")


def load_refs(path: str | os.PathLike) -> list[dict]:
    """Loads a refs(*).p pickle (written by Python 2; strings decode as latin-1 when needed) with the
    restricted unpickler: UnsafePickleError for one that would build anything but plain data, ValueError
    naming the file for one that is not a pickle or not a list of refs."""
    path = os.fspath(path)
    with open(path, "rb") as f:
        raw = f.read()
    try:
        try:
            refs = _PlainUnpickler(raw, path).load()
        except UnicodeDecodeError:
            refs = _PlainUnpickler(raw, path, encoding="latin1").load()
    except UnsafePickleError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, IndexError, KeyError, AttributeError) as e:
        raise ValueError(f"{path} is not a readable refs pickle ({type(e).__name__}: {e})") from e
    if not isinstance(refs, list) or not all(isinstance(r, dict) for r in refs):
        raise ValueError(f"{path} holds a {type(refs).__name__}, not the list of ref dicts of the refer toolkit")
    return refs


def read_refcoco(refs_path: str | os.PathLike, image_root: str | os.PathLike | None, *,
                 instances_path: str | os.PathLike | None = None, split: str | None = None,
                 source: str | None = None, verify_images: bool = True,
                 stats: ConversionStats | None = None) -> Iterator[Record]:
    """Yields one Record per sentence of the refs in `split` (refer's rule: 'test' = every test* split,
    'testA' = splits containing 'A'; None = all). `source` defaults to the refs file's folder name."""
    stats = stats if stats is not None else ConversionStats()
    images = ImageStore(image_root, verify=verify_images)
    refs_path = os.fspath(refs_path)
    instances_path = instances_path or os.path.join(os.path.dirname(refs_path), "instances.json")
    source = source or os.path.basename(os.path.dirname(os.path.abspath(refs_path))) or "refcoco"
    if not source.startswith("ref"):
        source = "refcoco"
    refs = load_refs(refs_path)
    with open(instances_path, encoding="utf-8") as f:
        inst = json.load(f)
    imgs = {im["id"]: im for im in inst["images"]}
    cats = {c["id"]: c["name"] for c in inst.get("categories", [])}
    anns_of = collections.defaultdict(list)
    for a in inst["annotations"]:
        anns_of[a["image_id"]].append(a)

    refs = [r for r in refs if _in_split(r.get("split", ""), split)]
    refs.sort(key=lambda r: (r["image_id"], r["ref_id"]))  # neighbours share the image: decode it once
    for ref in refs:
        for sent in ref.get("sentences", []):
            name = f"{source}:{ref['ref_id']}.{sent.get('sent_id')}"
            rec = stats.guard(name, lambda ref=ref, sent=sent, name=name: _build(
                ref, sent, name, imgs, anns_of, cats, images, source), require_dialogue=True)
            if rec is not None:
                yield rec


def _in_split(ref_split: str, want: str | None) -> bool:
    if not want:
        return True
    if want in ("testA", "testB", "testC"):
        return "test" in ref_split and want[-1] in ref_split
    if want == "test":
        return "test" in ref_split
    return ref_split == want


def _build(ref, sent, name, imgs, anns_of, cats, images: ImageStore, source: str) -> Record:
    im = imgs.get(ref["image_id"])
    if im is None:
        raise RejectedError(BAD_ANNOTATION, f"record {name}: image {ref['image_id']} is not in instances.json")
    anns = anns_of[ref["image_id"]]
    ann_ids = [a["id"] for a in anns]
    if ref["ann_id"] not in ann_ids:
        raise RejectedError(BAD_ANNOTATION, f"record {name}: annotation {ref['ann_id']} is not in instances.json")
    fname = im["file_name"]
    data, w, h = images.load(name, [fname, f"train2014/{fname}", f"val2014/{fname}"])
    check_size(name, im.get("width"), im.get("height"), w, h)
    text = str(sent.get("sent") or sent.get("raw") or "").strip()
    meta = {"global_image_id": f"coco_{ref['image_id']}", "file_name": fname, "ref_id": ref["ref_id"],
            "sent_id": sent.get("sent_id"), "ann_id": ref["ann_id"], "split": ref.get("split", ""),
            "ann_ids": ann_ids}
    return Record(image=data, width=w, height=h, image_id=f"{ref['ref_id']}.{sent.get('sent_id')}",
                  boxes=xywh_to_xyxy([a["bbox"] for a in anns]),
                  labels=[cats.get(a.get("category_id"), "") for a in anns],
                  target=ann_ids.index(ref["ann_id"]), request=text, source=source, meta=meta)
