"""Tiny files in each public source's downloaded format, for smoke runs and tests of the whole path.

    python -m data_pipelines.samples --out DIR [--images N]

writes, under DIR, the layouts docs/DATASETS.md and docs/PAPER_SCALE.md describe, with small synthetic
images (coloured rectangles on noise, 64 x 48 px) whose objects the annotations name:

    coco/train2014/COCO_train2014_<12 digits>.jpg, coco/annotations/instances_train2014.json
    refer/refcoco/refs(unc).p, refer/refcoco/instances.json
    guesswhat/guesswhat.train.jsonl.gz
    visdial/visdial_1.0_train.json
    openimages/validation/<ImageID>.jpg, openimages/validation-annotations-bbox.csv (sorted by ImageID),
        openimages/class-descriptions-boxable.csv
    invig/invig_{train,val,test}.jsonl (TiO rows on the OpenImages images)
    sa1b/sa_000000.tar (pairs sa_<id>.jpg + sa_<id>.json), sa1b/sa_000001/ (an extracted shard)

Every file is real-format (the converters read them unchanged); the content is random. Nothing here is
downloaded. `write_samples` returns the paths by name.
"""

from __future__ import annotations

import argparse
import gzip
import io
import json
import os
import pickle
import sys
import tarfile

import numpy as np
from PIL import Image

W, H = 64, 48
COLOURS = {"red": (220, 40, 40), "green": (40, 180, 60), "blue": (40, 70, 220), "yellow": (230, 210, 40)}
THINGS = ("cup", "ball", "box", "bottle")


def _scene(rng: np.random.Generator, n_objects: int = 3):
    """(JPEG bytes, [(label, colour, [x0, y0, x1, y1])]) of one image with n_objects rectangles."""
    arr = rng.integers(90, 160, (H, W, 3), dtype=np.uint8)
    objects = []
    for k in range(n_objects):
        w, h = int(rng.integers(10, 22)), int(rng.integers(10, 20))
        x0 = int(min(W - w - 1, k * (W // n_objects) + rng.integers(0, 4)))
        y0 = int(rng.integers(1, H - h - 1))
        colour = list(COLOURS)[int(rng.integers(len(COLOURS)))]
        arr[y0:y0 + h, x0:x0 + w] = COLOURS[colour]
        objects.append((str(THINGS[int(rng.integers(len(THINGS)))]), colour, [x0, y0, x0 + w, y0 + h]))
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, "JPEG", quality=90)
    return buf.getvalue(), objects


def _write(path: str, data: bytes | str) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as f:
        f.write(data if isinstance(data, bytes) else data.encode("utf-8"))


def _xywh(box) -> list[float]:
    return [float(box[0]), float(box[1]), float(box[2] - box[0]), float(box[3] - box[1])]


def _dialogue(objects, t: int, rng: np.random.Generator) -> tuple[str, list[tuple[str, str]]]:
    label, colour, _ = objects[t]
    side = "left" if t == 0 else "right" if t == len(objects) - 1 else "middle"
    request = f"give me the {label}" if rng.random() < 0.5 else f"pass me that {label} please"
    return request, [(f"do you mean the {colour} one?", "yes"), (f"the one on the {side}?", f"yes, the {side} one")]


def write_samples(out: str, n_images: int = 12, seed: int = 0) -> dict[str, str]:
    """Writes every source's files under `out` (n_images >= 6 images per image set); returns their paths."""
    if n_images < 6:
        raise ValueError(f"write_samples needs n_images >= 6 (train, val and test InViG images), got {n_images}")
    rng = np.random.default_rng(seed)
    p = {k: os.path.join(out, v) for k, v in {
        "coco_images": "coco", "coco_instances": "coco/annotations/instances_train2014.json",
        "refcoco_refs": "refer/refcoco/refs(unc).p", "guesswhat": "guesswhat/guesswhat.train.jsonl.gz",
        "visdial": "visdial/visdial_1.0_train.json", "openimages_images": "openimages/validation",
        "openimages_csv": "openimages/validation-annotations-bbox.csv",
        "openimages_classes": "openimages/class-descriptions-boxable.csv", "invig_dir": "invig", "sa1b": "sa1b",
        "sa1b_tar": "sa1b/sa_000000.tar", "sa1b_dir": "sa1b/sa_000001"}.items()}

    # COCO train2014 images: COCO detection, RefCOCO, GuessWhat?! and VisDial train all use them
    cats = {name: i + 1 for i, name in enumerate(THINGS)}
    images, anns, coco_objects = [], [], {}
    for i in range(1, n_images + 1):
        data, objects = _scene(rng)
        fname = f"COCO_train2014_{i:012d}.jpg"
        _write(os.path.join(p["coco_images"], "train2014", fname), data)
        images.append({"id": i, "file_name": fname, "width": W, "height": H})
        coco_objects[i] = []
        for k, (label, colour, box) in enumerate(objects):
            ann_id = i * 100 + k
            anns.append({"id": ann_id, "image_id": i, "bbox": _xywh(box), "category_id": cats[label], "iscrowd": 0,
                         "area": _xywh(box)[2] * _xywh(box)[3]})
            coco_objects[i].append((ann_id, label, colour, box))
    instances = {"images": images, "annotations": anns,
                 "categories": [{"id": v, "name": k} for k, v in cats.items()]}
    _write(p["coco_instances"], json.dumps(instances))

    # RefCOCO (refer toolkit): a Python-2-protocol pickle of refs + instances.json beside it
    refs = []
    for i, objs in coco_objects.items():
        ann_id, label, colour, _ = objs[int(rng.integers(len(objs)))]
        refs.append({"ref_id": i, "ann_id": ann_id, "image_id": i, "category_id": cats[label],
                     "split": "train" if i % 4 else "val", "sent_ids": [i],
                     "file_name": f"COCO_train2014_{i:012d}_{ann_id}.jpg",
                     "sentences": [{"sent_id": i, "sent": f"{colour} {label}", "raw": f"{colour} {label}",
                                    "tokens": [colour, label]}]})
    os.makedirs(os.path.dirname(p["refcoco_refs"]), exist_ok=True)
    with open(p["refcoco_refs"], "wb") as f:
        pickle.dump(refs, f, protocol=2)
    _write(os.path.join(os.path.dirname(p["refcoco_refs"]), "instances.json"), json.dumps(instances))

    # GuessWhat?! games
    games = []
    for i, objs in coco_objects.items():
        t = int(rng.integers(len(objs)))
        games.append({"id": i, "status": "success", "object_id": objs[t][0], "questioner_id": 0, "timestamp": "",
                      "image": {"id": i, "file_name": f"COCO_train2014_{i:012d}.jpg", "width": W, "height": H},
                      "objects": [{"id": a, "category": lab, "category_id": cats[lab], "bbox": _xywh(b),
                                   "area": _xywh(b)[2] * _xywh(b)[3]} for a, lab, _, b in objs],
                      "qas": [{"id": 1, "question": f"is it a {objs[t][1]}?", "answer": "Yes"},
                              {"id": 2, "question": f"is it {objs[t][2]}?", "answer": "Yes"}]})
    os.makedirs(os.path.dirname(p["guesswhat"]), exist_ok=True)
    with gzip.open(p["guesswhat"], "wt", encoding="utf-8") as f:
        f.writelines(json.dumps(g) + "\n" for g in games)

    # VisDial v1.0 train: captions and question-answer rounds by index
    questions = ["what colour is it", "how many objects", "is it indoors"]
    answers = ["red", "three", "yes", "no"]
    dialogs = [{"image_id": i, "caption": f"a {objs[0][2]} {objs[0][1]} and other things",
                "dialog": [{"question": int(rng.integers(3)), "answer": int(rng.integers(4))} for _ in range(2)]}
               for i, objs in coco_objects.items()]
    _write(p["visdial"], json.dumps({"version": "1.0", "split": "train",
                                     "data": {"questions": questions, "answers": answers, "dialogs": dialogs}}))

    # OpenImages: <ImageID>.jpg, the box CSV sorted by ImageID (normalised coordinates), class names
    mids = {name: f"/m/0{k}x" for k, name in enumerate(THINGS)}
    rows, oi_objects = [], {}
    for _ in range(n_images):
        image_id = f"{rng.integers(1 << 60):016x}"
        data, objects = _scene(rng)
        _write(os.path.join(p["openimages_images"], f"{image_id}.jpg"), data)
        oi_objects[image_id] = objects
    for image_id in sorted(oi_objects):
        for label, _, b in oi_objects[image_id]:
            rows.append(f"{image_id},xclick,{mids[label]},1,{b[0] / W:.6f},{b[2] / W:.6f},{b[1] / H:.6f},"
                        f"{b[3] / H:.6f},0,0,0,0,0")
    _write(p["openimages_csv"], "ImageID,Source,LabelName,Confidence,XMin,XMax,YMin,YMax,IsOccluded,IsTruncated,"
                                "IsGroupOf,IsDepiction,IsInside\n" + "\n".join(rows) + "\n")
    _write(p["openimages_classes"], "".join(f"{m},{name.capitalize()}\n" for name, m in mids.items()))

    # InViG (TiO rows) on the OpenImages images: the request is the answer of the first pair
    ids = sorted(oi_objects)
    k = max(2, n_images // 6)  # val and test images, apart from train's
    for split, chosen in (("train", ids[:-2 * k]), ("val", ids[-2 * k:-k]), ("test", ids[-k:])):
        lines = []
        for j, image_id in enumerate(chosen):
            objects = oi_objects[image_id]
            t = int(rng.integers(len(objects)))
            request, turns = _dialogue(objects, t, rng)
            lines.append(json.dumps({"id": f"invig.{split}.{j}", "image_path": f"openimages_v1.2/{image_id}.jpg",
                                     "bbox": [float(v) for v in objects[t][2]], "category": objects[t][0],
                                     "global_image_id": f"openimages_{image_id}",
                                     "dialog": [["", request], *[list(q) for q in turns]]}))
        _write(os.path.join(p["invig_dir"], f"invig_{split}.jsonl"), "\n".join(lines) + "\n")

    # SA-1B: one tar shard and one extracted shard, pairs sa_<id>.jpg + sa_<id>.json
    def sa1b_pair(image_id: int) -> tuple[bytes, bytes]:
        data, objects = _scene(rng, n_objects=4)
        annotations = []
        for k, (_, _, b) in enumerate(objects):
            annotations.append({"id": image_id * 1000 + k, "bbox": _xywh(b), "area": int(_xywh(b)[2] * _xywh(b)[3]),
                                "segmentation": {"size": [H, W], "counts": "PPYo0"}, "predicted_iou": 0.95,
                                "stability_score": 0.97, "crop_box": [0, 0, W, H],
                                "point_coords": [[(b[0] + b[2]) / 2, (b[1] + b[3]) / 2]]})
        # what the filters drop: a speck, the whole image, a low-quality mask, a near-copy of object 0
        b0 = objects[0][2]
        for k, (bbox, iou) in enumerate((([1, 1, 2, 2], 0.99), ([0, 0, W, H], 0.99), ([5, 5, 20, 20], 0.5),
                                         ([b0[0], b0[1], b0[2] - b0[0] - 1, b0[3] - b0[1]], 0.9))):
            annotations.append({"id": image_id * 1000 + 10 + k, "bbox": [float(v) for v in bbox],
                                "area": int(bbox[2] * bbox[3]), "segmentation": {"size": [H, W], "counts": "PPYo0"},
                                "predicted_iou": iou, "stability_score": 0.96, "crop_box": [0, 0, W, H],
                                "point_coords": [[bbox[0] + 1, bbox[1] + 1]]})
        meta = {"image": {"image_id": image_id, "width": W, "height": H, "file_name": f"sa_{image_id}.jpg"},
                "annotations": annotations}
        return data, json.dumps(meta).encode()

    per_shard = max(1, n_images // 2)
    os.makedirs(p["sa1b"], exist_ok=True)
    tmp = f"{p['sa1b_tar']}.tmp-{os.getpid()}"
    with tarfile.open(tmp, "w") as tar:
        for image_id in range(1, per_shard + 1):
            for suffix, data in zip((".jpg", ".json"), sa1b_pair(image_id), strict=True):
                info = tarfile.TarInfo(f"sa_{image_id}{suffix}")
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
    os.replace(tmp, p["sa1b_tar"])
    for image_id in range(per_shard + 1, 2 * per_shard + 1):
        jpg, js = sa1b_pair(image_id)
        _write(os.path.join(p["sa1b_dir"], f"sa_{image_id}.jpg"), jpg)
        _write(os.path.join(p["sa1b_dir"], f"sa_{image_id}.json"), js)
    return p


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m data_pipelines.samples", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="directory to write the files under")
    ap.add_argument("--images", type=int, default=12, help="images per image set")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    for name, path in write_samples(a.out, a.images, a.seed).items():
        print(f"{name}: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
