"""Dataset readers: each parses a small file written here in the dataset's real format, with tiny images."""

import gzip
import io
import json
import os
import pickle
import subprocess
import sys
import tarfile

import numpy as np
import pytest
from PIL import Image

from data_pipelines import pools
from data_pipelines._common import ConversionStats
from data_pipelines.detection import read_coco_detection, read_openimages
from data_pipelines.guesswhat import NEUTRAL_REQUEST, read_guesswhat
from data_pipelines.invig import read_invig
from data_pipelines.records import RecordReader
from data_pipelines.refcoco import read_refcoco
from data_pipelines.sa1b import LABEL, BoxFilters, read_sa1b
from data_pipelines.visdial import read_visdial


def _img(path, size, fmt):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (size[1], size[0], 3), np.uint8)).save(path, fmt)
    with open(path, "rb") as f:
        return f.read()


@pytest.fixture
def imgs(tmp_path):
    """A PNG (40x30), a JPEG (50x40) and a corrupt file, under COCO-style names."""
    root = tmp_path / "images"
    png = _img(str(root / "train2014" / "COCO_train2014_000000000001.jpg"), (40, 30), "PNG")  # PNG bytes, .jpg name
    jpg = _img(str(root / "val2014" / "COCO_val2014_000000000002.jpg"), (50, 40), "JPEG")
    good = _img(str(root / "a1b2c3.jpg"), (50, 40), "JPEG")
    with open(root / "corrupt.jpg", "wb") as f:  # a JPEG cut in half
        f.write(good[: len(good) // 2])
    return {"root": str(root), "png": png, "jpg": jpg, "oi": good}


def _write_jsonl_gz(path, rows):
    with gzip.open(path, "wt") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")


# -- InViG ----------------------------------------------------------------------------------------
def test_invig_tio_rows(tmp_path, imgs):
    rows = [
        {"id": "invig.7", "image_path": "openimages_v1.2/a1b2c3.jpg", "bbox": [5.5, 6.0, 20.0, 30.25],
         "category": "mug", "global_image_id": "openimages_a1b2c3",
         "dialog": [["", "Pass me the mug."], ["Which one?", "The red one."], ["On the left?", "Yes."],
                    ["OK, here you are.", "Thanks."]]},
        {"id": "invig.8", "img": "a1b2c3.jpg", "prompt": "I want a drink.", "bbox": [1, 1, 10, 10], "cate": "cup",
         "qas": [{"q": "The cup?", "a": "Yes."}]},
        {"id": "invig.9", "image_path": "nowhere.jpg", "bbox": [1, 1, 10, 10], "dialog": [["", "x"], ["q?", "a"]]},
        {"id": "invig.10", "image_path": "a1b2c3.jpg", "bbox": [1, 1, 60, 10], "dialog": [["", "x"], ["q?", "a"]]},
    ]
    ann = tmp_path / "invig_train.json"
    ann.write_text(json.dumps(rows))
    stats = ConversionStats()
    recs = list(read_invig(ann, imgs["root"], split="train", stats=stats))
    assert [r.image_id for r in recs] == ["invig.7", "invig.8"]
    r = recs[0]
    assert r.request == "Pass me the mug."
    assert r.turns == [("Which one?", "The red one."), ("On the left?", "Yes.")]  # closing pair dropped like TiO
    np.testing.assert_array_equal(r.boxes, [[5.5, 6.0, 20.0, 30.25]])
    assert (r.target, r.labels, r.width, r.height) == (0, ["mug"], 50, 40)  # size read from the JPEG header
    assert r.image == imgs["oi"] and r.labeled and r.meta["split"] == "train"
    assert recs[1].request == "I want a drink." and recs[1].turns == [("The cup?", "Yes.")]
    assert stats.converted == 2 and stats.rejected == {"missing_image": 1, "box_outside_image": 1}
    assert "invig:invig.9" in stats.examples["missing_image"][0]


def test_invig_parquet_rows_with_embedded_image(tmp_path, imgs):
    """The Hugging Face export (`jxu124/invig` parquet): TiO rows with the image bytes inside the row."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = [{"id": f"invig.{i}", "image_path": "elsewhere/x.jpg", "bbox": [2.0, 3.0, 20.0, 30.0],
             "category": "mug", "dialog": [["", f"Pass me mug {i}."], ["Which one?", "The red one."]],
             "image": {"bytes": imgs["oi"], "path": "x.jpg"}} for i in range(3)]
    ann = tmp_path / "invig_validation.parquet"
    pq.write_table(pa.Table.from_pylist(rows), ann, row_group_size=2)  # two row groups
    stats = ConversionStats()
    recs = list(read_invig(ann, str(tmp_path / "no_images_here"), split="validation", stats=stats))
    assert [r.request for r in recs] == [f"Pass me mug {i}." for i in range(3)]
    assert recs[0].turns == [("Which one?", "The red one.")] and recs[0].image == imgs["oi"]
    assert (recs[0].width, recs[0].height) == (50, 40) and stats.converted == 3 and not stats.rejected


def test_invig_api_layout_matches_target_among_objects(tmp_path, imgs):
    row = {"id": 3, "filename": "a1b2c3.jpg", "width": 50, "height": 40,
           "ann": {"bboxes": [[0, 0, 10, 10], [20, 20, 40, 35]], "ref_exp": "Give me that.",
                   "questions": ["The big one?"], "answers": ["Yes."], "ref_bboxes": [[20, 20, 40, 35]]}}
    wrong = {**row, "id": 4, "width": 51}  # annotation size disagrees with the file
    # TiO row whose raw_anns lists the image's objects (InViG xyxy) and raw_target the user's target
    objs = {"objects": [{"bbox": [0, 0, 10, 10], "label": "Cup"}, {"bbox": [2, 2, 30, 30], "label": "Mug"}]}
    tio = {"id": "invig.5", "image_path": "a1b2c3.jpg", "bbox": [2, 2, 30, 30], "category": "mug",
           "raw_target": [1], "raw_anns": json.dumps(objs), "dialog": ["Hand me that.", "This one?", "Yes."]}
    ann = tmp_path / "invig21k_valid_anns.jsonl"
    ann.write_text("\n".join([json.dumps(row), json.dumps(wrong), "{not json", json.dumps(tio)]) + "\n")
    stats = ConversionStats()
    r, r2 = read_invig(ann, imgs["root"], stats=stats)
    assert r.target == 1 and r.boxes.shape == (2, 4) and r.request == "Give me that."
    assert r.turns == [("The big one?", "Yes.")]
    assert r2.target == 1 and r2.labels == ["Cup", "Mug"] and r2.request == "Hand me that."  # flat utterances
    assert r2.turns == [("This one?", "Yes.")]
    assert stats.rejected == {"size_mismatch": 1, "bad_annotation": 1}


# -- GuessWhat?! ---------------------------------------------------------------------------------
def _game(gid, status="success", file_name="COCO_train2014_000000000001.jpg", bbox2=(10.0, 5.0, 20.5, 24.0)):
    return {"id": gid, "status": status, "object_id": 102, "questioner_id": 1, "timestamp": "2016-07-08",
            "image": {"id": 1, "file_name": file_name, "width": 40, "height": 30, "coco_url": "http://x/y.jpg"},
            "objects": [{"id": 101, "category": "cup", "category_id": 47, "bbox": [1.0, 2.0, 3.0, 4.0], "area": 12},
                        {"id": 102, "category": "dog", "category_id": 18, "bbox": list(bbox2), "area": 9}],
            "qas": [{"id": 1, "question": "is it an animal?", "answer": "Yes"},
                    {"id": 2, "question": "is it the cup?", "answer": "No"}]}


def test_guesswhat(tmp_path, imgs):
    tio_style = {"dialogue_id": 9, "status": "success", "object_id": 102, "picture_id": 1,
                 "picture": {"file_name": "COCO_train2014_000000000001.jpg", "width": 40, "height": 30},
                 "objects": {str(o["id"]): {**{k: v for k, v in o.items() if k != "id"}, "object_id": o["id"]}
                             for o in _game(0)["objects"]},
                 "qas": [{"q": "is it a dog?", "a": "Yes", "id": 5}]}
    ann = tmp_path / "guesswhat.valid.jsonl.gz"
    _write_jsonl_gz(ann, [_game(1), _game(2, status="failure"), _game(3, bbox2=(30, 5, 20, 10)),
                          _game(4, file_name="corrupt.jpg"), _game(5, bbox2=(10, 5, 0, 10)), tio_style])
    stats = ConversionStats()
    recs = list(read_guesswhat(ann, imgs["root"], stats=stats))
    assert [r.image_id for r in recs] == ["1", "9"]
    r = recs[0]
    np.testing.assert_array_equal(r.boxes, [[1.0, 2.0, 4.0, 6.0], [10.0, 5.0, 30.5, 29.0]])  # xywh -> xyxy exactly
    assert r.target == 1 and r.labels == ["cup", "dog"] and r.request == NEUTRAL_REQUEST
    assert r.turns == [("is it an animal?", "Yes"), ("is it the cup?", "No")]
    assert r.image == imgs["png"] and (r.width, r.height) == (40, 30) and r.meta["split"] == "valid"
    assert recs[1].target == 1 and recs[1].turns == [("is it a dog?", "Yes")]
    # the failed game is skipped, not an error
    assert stats.rejected == {"box_outside_image": 1, "bad_image": 1, "degenerate_box": 1}


# -- RefCOCO -------------------------------------------------------------------------------------
def test_refcoco(tmp_path, imgs):
    d = tmp_path / "refcoco+"
    d.mkdir()
    refs = [
        {"ref_id": 10, "ann_id": 1002, "image_id": 1, "category_id": 18, "split": "train", "sent_ids": [1, 2],
         "file_name": "COCO_train2014_000000000001_1002.jpg",
         "sentences": [{"sent_id": 1, "sent": "dog on right", "raw": "Dog on right", "tokens": ["dog", "on", "right"]},
                       {"sent_id": 2, "sent": "brown dog", "raw": "brown dog.", "tokens": ["brown", "dog"]}]},
        {"ref_id": 11, "ann_id": 2001, "image_id": 2, "category_id": 47, "split": "testA", "sent_ids": [3],
         "file_name": "x", "sentences": [{"sent_id": 3, "sent": "left cup", "raw": "left cup", "tokens": []}]},
        {"ref_id": 12, "ann_id": 1001, "image_id": 1, "category_id": 47, "split": "val", "sent_ids": [4],
         "file_name": "x", "sentences": [{"sent_id": 4, "sent": "cup", "raw": "cup", "tokens": []}]},
    ]
    with open(d / "refs(unc).p", "wb") as f:
        pickle.dump(refs, f, protocol=2)
    inst = {"images": [{"id": 1, "file_name": "COCO_train2014_000000000001.jpg", "width": 40, "height": 30},
                       {"id": 2, "file_name": "COCO_val2014_000000000002.jpg", "width": 50, "height": 40}],
            "annotations": [{"id": 1001, "image_id": 1, "bbox": [1.0, 2.0, 3.0, 4.0], "category_id": 47, "iscrowd": 0},
                            {"id": 1002, "image_id": 1, "bbox": [10.0, 5.0, 20.5, 24.0], "category_id": 18},
                            {"id": 2001, "image_id": 2, "bbox": [0, 0, 0, 5], "category_id": 47}],
            "categories": [{"id": 18, "name": "dog"}, {"id": 47, "name": "cup"}]}
    (d / "instances.json").write_text(json.dumps(inst))
    stats = ConversionStats()
    recs = list(read_refcoco(d / "refs(unc).p", imgs["root"], split="train", stats=stats))
    assert [r.request for r in recs] == ["dog on right", "brown dog"]
    r = recs[0]
    assert r.source == "refcoco+" and r.turns == [] and r.target == 1 and r.labels == ["cup", "dog"]
    np.testing.assert_array_equal(r.boxes, [[1.0, 2.0, 4.0, 6.0], [10.0, 5.0, 30.5, 29.0]])
    assert r.meta["global_image_id"] == "coco_1" and stats.total_rejected == 0
    test = list(read_refcoco(d / "refs(unc).p", imgs["root"], split="testA", stats=stats))
    assert test == [] and stats.rejected == {"degenerate_box": 1}
    assert len(list(read_refcoco(d / "refs(unc).p", imgs["root"]))) == 3  # all splits, minus the bad one


# -- VisDial -------------------------------------------------------------------------------------
def test_visdial(tmp_path, imgs):
    vd = {"version": "1.0", "split": "train", "data": {
        "questions": ["is it sunny", "how many dogs?", "any people"],
        "answers": ["yes", "two", "no", "maybe"],
        "dialogs": [
            {"image_id": 1, "caption": "a dog on a lawn",
             "dialog": [{"question": 0, "answer": 0, "answer_options": [0, 1, 2, 3], "gt_index": 0},
                        {"question": 1, "answer": 1, "answer_options": [3, 1], "gt_index": 1},
                        {"question": 2, "answer_options": [2, 3]}]},  # test-style unanswered last round
            {"image_id": 2, "caption": "cups", "dialog": [{"question": 0, "answer": 2}]},
            {"image_id": 77, "caption": "missing", "dialog": []}]}}
    ann = tmp_path / "visdial_1.0_train.json"
    ann.write_text(json.dumps(vd))
    stats = ConversionStats()
    recs = list(read_visdial(ann, imgs["root"], keep_answer_options=True, stats=stats))
    assert len(recs) == 2 and stats.rejected == {"missing_image": 1}
    r = recs[0]
    assert r.caption == "a dog on a lawn" and r.turns == [("is it sunny?", "yes"), ("how many dogs?", "two")]
    assert r.target == -1 and r.boxes.shape == (0, 4) and not r.labeled and r.request == ""
    assert r.meta["answer_options"][1] == ["maybe", "two"] and r.meta["gt_index"][:2] == [0, 1]
    assert recs[1].image == imgs["jpg"] and (recs[1].width, recs[1].height) == (50, 40)  # found in val2014/


# -- detection sets ------------------------------------------------------------------------------
def test_coco_detection(tmp_path, imgs):
    inst = {"images": [{"id": 1, "file_name": "train2014/COCO_train2014_000000000001.jpg", "width": 40, "height": 30},
                       {"id": 2, "file_name": "val2014/COCO_val2014_000000000002.jpg", "width": 50, "height": 40},
                       {"id": 3, "file_name": "val2014/none.jpg", "width": 5, "height": 5}],
            "annotations": [{"id": 1, "image_id": 1, "bbox": [1.5, 2, 3, 4], "category_id": 1, "iscrowd": 0},
                            {"id": 2, "image_id": 1, "bbox": [0, 0, 40, 30], "category_id": 2, "iscrowd": 1},
                            {"id": 3, "image_id": 2, "bbox": [0, 0, 2, 2], "category_id": 2, "iscrowd": 1},
                            {"id": 4, "image_id": 3, "bbox": [0, 0, 2, 2], "category_id": 2}],
            "categories": [{"id": 1, "name": "person"}, {"id": 2, "name": "crowd"}]}
    ann = tmp_path / "instances_val2017.json"
    ann.write_text(json.dumps(inst))
    stats = ConversionStats()
    (r,) = read_coco_detection(ann, imgs["root"], stats=stats)
    np.testing.assert_array_equal(r.boxes, [[1.5, 2, 4.5, 6]])
    assert r.labels == ["person"] and r.target == -1 and r.request == "" and r.turns == []
    assert stats.rejected == {"no_boxes": 1, "missing_image": 1}  # image 2 had only a crowd box


def test_openimages(tmp_path, imgs):
    csv = ("ImageID,Source,LabelName,Confidence,XMin,XMax,YMin,YMax,IsOccluded,IsTruncated,IsGroupOf,IsDepiction,"
           "IsInside\n"
           "a1b2c3,xclick,/m/01,1,0.1,0.5,0.25,1.0,0,0,0,0,0\n"
           "a1b2c3,xclick,/m/02,1,0.0,1.0,0.0,1.0,0,0,1,0,0\n"
           "corrupt,xclick,/m/01,1,0.1,0.5,0.25,1.0,0,0,0,0,0\n"
           "a1b2c3,xclick,/m/01,1,0.1,0.5,0.25,1.0,0,0,0,0,0\n")
    ann = tmp_path / "validation-annotations-bbox.csv"
    ann.write_text(csv)
    classes = tmp_path / "class-descriptions-boxable.csv"
    classes.write_text("/m/01,Mug\n/m/02,Person\n")
    stats = ConversionStats()
    (r,) = read_openimages(ann, imgs["root"], class_names=classes, stats=stats)
    np.testing.assert_allclose(r.boxes, [[5.0, 10.0, 25.0, 40.0]], atol=1e-5)  # normalised * (50, 40)
    assert r.labels == ["Mug"] and r.meta["label_mids"] == ["/m/01"] and r.target == -1
    assert stats.rejected == {"bad_image": 1, "bad_annotation": 1}  # corrupt.jpg; a1b2c3's rows reappear


def test_corrupt_image_rejected_and_decode_can_be_skipped(tmp_path, imgs):
    csv = "ImageID,LabelName,XMin,XMax,YMin,YMax,IsGroupOf\ncorrupt,/m/01,0.1,0.5,0.2,0.9,0\n"
    ann = tmp_path / "boxes.csv"
    ann.write_text(csv)
    with open(os.path.join(imgs["root"], "corrupt.jpg"), "rb") as f:
        half = f.read()
    stats = ConversionStats()
    assert list(read_openimages(ann, imgs["root"], stats=stats)) == []
    assert stats.rejected == {"bad_image": 1} and "openimages:corrupt" in stats.examples["bad_image"][0]
    # without the full decode the (header-valid) truncated JPEG passes: the option trades safety for speed
    (r,) = read_openimages(ann, imgs["root"], verify_images=False)
    assert r.image == half and (r.width, r.height) == (50, 40)


# -- CLI -----------------------------------------------------------------------------------------
def test_cli_writes_readable_arrayrecord(tmp_path, imgs):
    ann = tmp_path / "guesswhat.train.jsonl"
    ann.write_text("\n".join(json.dumps(g) for g in [_game(1), _game(2, file_name="gone.jpg"), _game(3)]))
    out = tmp_path / "out" / "gw.arrayrecord"
    cmd = [sys.executable, "-m", "data_pipelines.convert", "guesswhat", "--ann", str(ann), "--images", imgs["root"],
           "--out", str(out), "--limit", "5"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=os.path.dirname(os.path.dirname(__file__)),
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert "converted: 2" in res.stderr and "missing_image: 1" in res.stderr
    reader = RecordReader(out)
    try:
        assert len(reader) == 2
        r = reader[1]
        assert r.image_id == "3" and r.source == "guesswhat" and r.target == 1 and r.meta["split"] == "train"
        Image.open(io.BytesIO(r.image)).load()
    finally:
        reader.close()
    assert not [f for f in os.listdir(out.parent) if ".tmp-" in f]  # atomic write left no temp file


# -- SA-1B and streamed pools ----------------------------------------------------------------------
def _sa1b_ann(ann_id, bbox, iou=0.95, stab=0.97):
    return {"id": ann_id, "bbox": bbox, "area": int(bbox[2] * bbox[3]),
            "segmentation": {"size": [40, 50], "counts": "x"}, "predicted_iou": iou, "stability_score": stab,
            "crop_box": [0, 0, 50, 40], "point_coords": [[1, 1]]}


def _sa1b_pair(image_id, anns, size=(50, 40)):
    buf = io.BytesIO()
    Image.fromarray(np.random.default_rng(image_id).integers(0, 255, (size[1], size[0], 3), np.uint8)).save(buf, "JPEG")
    meta = {"image": {"image_id": image_id, "width": 50, "height": 40, "file_name": f"sa_{image_id}.jpg"},
            "annotations": anns}
    return buf.getvalue(), json.dumps(meta).encode()


def _write_sa1b(tmp_path):
    """An extracted shard (sa_2, sa_10, sa_11: numeric order, not name order) and a tar shard (sa_20, sa_21,
    sa_22) with the masks the filters keep and drop."""
    good = [_sa1b_ann(1, [2, 2, 10, 10]), _sa1b_ann(2, [20, 5, 20, 20]), _sa1b_ann(3, [5, 20, 12, 12], iou=0.99)]
    drop = [_sa1b_ann(4, [0, 0, 3, 3]),  # 9 px of 2000: below min_area_frac
            _sa1b_ann(5, [0, 0, 50, 40], iou=0.99, stab=0.99),  # the whole image: above max_area_frac
            _sa1b_ann(6, [30, 25, 10, 10], iou=0.5),  # low predicted_iou
            _sa1b_ann(7, [30, 25, 10, 10], stab=0.5),  # low stability
            _sa1b_ann(8, [20, 5, 19, 20])]  # near-copy of 2 (IoU 0.95), smaller: ranked after it
    pairs = {2: _sa1b_pair(2, good + drop), 10: _sa1b_pair(10, good[:1]), 11: _sa1b_pair(11, drop[:4]),
             20: _sa1b_pair(20, good[1:]), 21: _sa1b_pair(21, good), 22: _sa1b_pair(22, good)}
    d = tmp_path / "sa1b" / "sa_000001"
    d.mkdir(parents=True)
    for i in (2, 10, 11):
        (d / f"sa_{i}.jpg").write_bytes(pairs[i][0])
        (d / f"sa_{i}.json").write_bytes(pairs[i][1])
    with tarfile.open(tmp_path / "sa1b" / "sa_000000.tar", "w") as tar:
        for i in (21, 20, 22):  # member order is not the index order
            for suffix, data in zip((".json", ".jpg"), pairs[i][::-1], strict=True):
                if (i, suffix) == (22, ".jpg"):
                    continue  # a pair without its image
                info = tarfile.TarInfo(f"sa_{i}{suffix}")
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
    return tmp_path / "sa1b"


def test_sa1b_dir_and_tar_shard_with_the_box_filters(tmp_path):
    root = _write_sa1b(tmp_path)
    stats = ConversionStats()
    recs = list(read_sa1b(str(root), stats=stats))
    # units in name order (the tar, then the directory), images by numeric id within each
    assert [r.image_id for r in recs] == ["sa_20", "sa_21", "sa_2", "sa_10"]
    assert stats.rejected == {"missing_image": 1, "no_boxes": 1}  # sa_22 has no jpg; sa_11 keeps no mask
    r = next(r for r in recs if r.image_id == "sa_2")
    assert r.meta["ann_ids"] == [2, 3, 1]  # largest first; 4-8 filtered out
    np.testing.assert_array_equal(r.boxes, [[20, 5, 40, 25], [5, 20, 17, 32], [2, 2, 12, 12]])
    assert r.labels == [LABEL] * 3 and r.target == -1 and r.source == "sa1b" and (r.width, r.height) == (50, 40)
    assert r.meta["global_image_id"] == "sa1b_2" and recs[0].meta["unit"] == "sa_000000.tar"
    # the tar's images are the same records as the directory's would be
    assert recs[1].boxes.tolist() == r.boxes.tolist() and recs[1].image == _sa1b_pair(21, [])[0]
    # every filter is a knob: ranked by score, at most 2, overlaps allowed, no area cap
    f = BoxFilters(rank="score", max_boxes=2, max_overlap_iou=1.0, max_area_frac=1.0)
    (r2,) = [x for x in read_sa1b(str(root / "sa_000001"), filters=f) if x.image_id == "sa_2"]
    assert r2.meta["ann_ids"] == [5, 3]  # 5 (the whole image, 0.99 x 0.99) now passes and ranks first
    # shards of the stable index: disjoint, together every image
    halves = [[x.image_id for x in read_sa1b(str(root), shard=s, num_shards=2)] for s in (0, 1)]
    assert halves == [["sa_20", "sa_10"], ["sa_21", "sa_2"]]  # indices 0, 2 (sa_22), 4 and 1, 3, 5 (sa_11)
    with pytest.raises(FileNotFoundError, match="holds no SA-1B tar shard"):
        list(read_sa1b(str(tmp_path / "nothing")))
    with pytest.raises(ValueError, match="max_area_frac"):
        BoxFilters(min_area_frac=0.6)


def test_streamed_pools_index_like_a_record_file(tmp_path, imgs):
    root = _write_sa1b(tmp_path)
    csv = ("ImageID,Source,LabelName,Confidence,XMin,XMax,YMin,YMax,IsOccluded,IsTruncated,IsGroupOf,IsDepiction,"
           "IsInside\n"
           "a1b2c3,xclick,/m/01,1,0.1,0.5,0.25,1.0,0,0,0,0,0\n"
           "b0,xclick,/m/01,1,0.1,0.5,0.25,1.0,0,0,0,0,0\n"
           "b0,xclick,/m/02,1,0.0,0.2,0.0,0.5,0,0,0,0,0\n"
           "c9,xclick,/m/01,1,0.1,0.5,0.25,1.0,0,0,0,0,0\n"
           "a1b2c3,xclick,/m/02,1,0.0,0.2,0.0,0.5,0,0,0,0,0\n")  # out of order: rejected
    (tmp_path / "boxes.csv").write_text(csv)
    (tmp_path / "classes.csv").write_text("/m/01,Mug\n/m/02,Person\n")
    for name in ("b0", "c9"):
        (tmp_path / "oi" / "train").mkdir(parents=True, exist_ok=True)
        (tmp_path / "oi" / "train" / f"{name}.jpg").write_bytes(imgs["oi"])
    (tmp_path / "oi" / "a1b2c3.jpg").write_bytes(imgs["oi"])
    oi = f"openimages:{tmp_path / 'boxes.csv'},{tmp_path / 'classes.csv'}:{tmp_path / 'oi'}"
    pool = pools.open_pool([f"sa1b:{root}", oi])
    try:
        assert len(pool) == 6 + 4 and pool.name == "sa1b+openimages"
        items = list(pool.read(range(10)))
        assert [i for i, *_ in items] == list(range(10))
        assert [(r.image_id if r else reason) for _, r, reason, _ in items] == [
            "sa_20", "sa_21", "missing_image", "sa_2", "sa_10", "no_boxes", "a1b2c3", "b0", "c9", "bad_annotation"]
        # a record from the stream is what the converter writes
        (b0,) = [r for r in read_openimages(tmp_path / "boxes.csv", tmp_path / "oi",
                                            class_names=tmp_path / "classes.csv") if r.image_id == "b0"]
        assert items[7][1].to_bytes() == b0.to_bytes() and items[7][1].labels == ["Mug", "Person"]
        # any increasing subset streams alone, across the sources' border
        assert [(i, r.image_id) for i, r, *_ in pool.read([4, 8])] == [(4, "sa_10"), (8, "c9")]
        counts = pool.unit_counts()
        assert sorted(counts.values()) == [3, 3, 4]
    finally:
        pool.close()
    # counted before: no counting pass, the same index
    again = pools.open_pool([f"sa1b:{root}", oi], counts=counts)
    assert again.pools[0]._counts == [3, 3] and again.pools[1]._count == 4 and len(again) == 10
    assert again.fingerprint() == pool.fingerprint()
    for bad, match in (("openimages:x.csv", "openimages:CSV"), (f"openimages:{tmp_path}/no.csv:{tmp_path}", "no.csv"),
                       ("sa1b:", "needs a path")):
        with pytest.raises((pools.PoolSpecError, FileNotFoundError), match=match):
            pools.open_pool(bad)
