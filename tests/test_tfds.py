"""TFDS in the input pipeline: the records builder (prepare, read back), `tfds:` mixture keys giving the
batches the native files give, the catalog adapters on tiny fake datasets, the box conversion, errors."""

import io
import os
import pickle

import ml_collections
import numpy as np
import pytest
import tensorflow_datasets as tfds
from etils import epath
from PIL import Image

from configs import common
from data_pipelines import records as rec_lib
from data_pipelines import tfds_records as tr
from sinvig_jax import input_pipeline as ip
from sinvig_jax.input_pipeline import _sources
from sinvig_jax.prompts import Task
from sinvig_jax.tokenizer import EOS_ID, Tokenizer
from tests.conftest import tiny_train_config

FIELDS = ("image", "width", "height", "image_id", "labels", "target", "request", "turns", "caption", "source", "meta")


def _image(w, h, fmt="JPEG") -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (w, h), (90, 120, 30)).save(buf, format=fmt)
    return buf.getvalue()


def _assert_same_record(a: rec_lib.Record, b: rec_lib.Record):
    for f in FIELDS:
        assert getattr(a, f) == getattr(b, f), f
    assert a.boxes.dtype == b.boxes.dtype == np.float32 and np.array_equal(a.boxes, b.boxes)


@pytest.fixture(scope="module")
def prepared(tiny_world, tmp_path_factory):
    """The tiny world's train and val files prepared as tfds:sinvig_records/tiny:{train,val}."""
    tfds.disable_progress_bar()
    data_dir = tmp_path_factory.mktemp("tfds")
    files = [os.path.join(tiny_world["dir"], f"{s}.arrayrecord") for s in ("train", "val")]
    out = tr.prepare(files, data_dir, "tiny")
    return {"data_dir": str(data_dir), "out": out, "files": dict(zip(("train", "val"), files, strict=True))}


def test_bbox_conversion_round_trips_within_float32():
    rng = np.random.default_rng(0)
    # the order and scale, exactly: xyxy (10, 20, 30, 60) of a 100 x 200 image is yxyx (0.1, 0.1, 0.3, 0.3)
    np.testing.assert_array_equal(tr.xyxy_to_bbox([[10, 20, 30, 60]], 100, 200),
                                  np.float32([[0.1, 0.1, 0.3, 0.3]]))
    for w, h in [(96, 96), (640, 480), (1999, 17), (4032, 3024)]:
        xy = rng.uniform(0, 1, (500, 2)) * [w, h]
        b = np.concatenate([xy, xy + rng.uniform(0, 1, (500, 2)) * ([w, h] - xy)], 1).astype(np.float32)
        back = tr.bbox_to_xyxy(tr.xyxy_to_bbox(b, w, h), w, h)
        assert back.dtype == np.float32
        # one float32 rounding of the fraction, one of the product: within 2 ulps of the image's extent
        tol = 2 * np.spacing(np.float32(max(w, h)))
        assert np.abs(back - b).max() <= tol
    # a box up to a pixel outside the image (records allow it) is clipped into [0, 1] for TFDS
    assert tr.xyxy_to_bbox([[-0.5, 0, 10, 10.5]], 10, 10).tolist() == [[0.0, 0.0, 1.0, 1.0]]


def test_prepared_dataset_reads_back_the_records(prepared):
    out = prepared["out"]
    assert sorted(os.listdir(out)) == ["dataset_info.json", "features.json",
                                       "sinvig_records-train.array_record-00000-of-00001",
                                       "sinvig_records-val.array_record-00000-of-00001"]
    ds = tfds.data_source("sinvig_records/tiny:1.0.0", split="train", data_dir=prepared["data_dir"], download=False,
                          decoders={"image": tfds.decode.SkipDecoding()})
    native = rec_lib.RecordReader(prepared["files"]["train"])
    reader = tr.TfdsRecords("tfds:sinvig_records/tiny:train", prepared["data_dir"])
    assert len(ds) == len(reader) == len(native) == 60
    assert reader.files == [os.path.join(out, "sinvig_records-train.array_record-00000-of-00001")]
    for i in range(len(native)):
        rec, el = native[i], ds[i]
        _assert_same_record(tr.records_example_to_record(el), rec)  # field by field, in file order
        _assert_same_record(reader[i], rec)
        # the BBoxFeature is TFDS's view of the same boxes
        np.testing.assert_array_equal(np.asarray(el["boxes"]).reshape(-1, 4), tr.xyxy_to_bbox(rec.boxes, rec.width,
                                                                                             rec.height))
    native.close()


def test_tfds_key_gives_the_native_batches(prepared, tiny_world):
    tok = Tokenizer.load(tiny_world["tokenizer"])

    def config(mixture, val):
        c = tiny_train_config(tiny_world)
        c.data.mixture, c.data.source_tasks, c.data.val = mixture, {}, val
        c.data.tfds_data_dir = prepared["data_dir"]
        return c

    native = config({"train": 1.0}, "val")
    via_tfds = config({"tfds:sinvig_records/tiny:train": 1.0}, "tfds:sinvig_records/tiny:val")
    a = ip.make_train_iterator(native, tok, process_index=0, process_count=1)
    b = ip.make_train_iterator(via_tfds, tok, process_index=0, process_count=1)
    for _ in range(3):  # 24 examples: a reshuffle and every task the config trains
        x, y = next(a), next(b)
        assert sorted(x) == sorted(y)
        for k in x:
            assert x[k].dtype == y[k].dtype and x[k].tobytes() == y[k].tobytes(), k
    assert a.counters == b.counters and a.counters["examples"] == 24
    assert b.get_state()["files"]["tfds:sinvig_records/tiny:train"]["records"] == 60
    for x, y in zip(ip.make_eval_batches(native, tok, "val", [Task.GUESSER, Task.QUESTIONER]),
                    ip.make_eval_batches(via_tfds, tok, via_tfds.data.val, [Task.GUESSER, Task.QUESTIONER]),
                    strict=True):
        assert all(x[k].tobytes() == y[k].tobytes() for k in x)
    # the source pickles to grain workers unopened and reads the same there
    source = _sources.open_source(via_tfds, "tfds:sinvig_records/tiny:train")
    again = pickle.loads(pickle.dumps(source))
    assert again.reader._ds is None
    _assert_same_record(again.decode(again.raw(5)), source.decode(source.raw(5)))


def test_prepare_cli_and_bad_records(tmp_path, capsys):
    recs = [rec_lib.Record(image=_image(20, 10, "PNG"), width=20, height=10, image_id=str(i),
                           boxes=[[-0.5, 1, 20.5, 9.25]], labels=["cup"], target=0, request="the cup",
                           turns=[("which", "that one")], source="t", meta={"k": [1, 2.5, "x"]}) for i in range(3)]
    rec_lib.write_records(tmp_path / "cups.arrayrecord", recs)
    args = ["prepare", "--records", str(tmp_path / "cups.arrayrecord"), "--data_dir", str(tmp_path / "d")]
    assert tr.main(args) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "tfds:sinvig_records/cups:cups"
    reader = tr.TfdsRecords("tfds:sinvig_records/cups:cups", tmp_path / "d")
    _assert_same_record(reader[2], recs[2])  # a box a pixel outside the image: exact in pixel_boxes
    assert tr.main(args) == 2 and "prepared already" in capsys.readouterr().err
    assert tr.main(args + ["--overwrite"]) == 0
    _assert_same_record(tr.TfdsRecords("tfds:sinvig_records/cups:cups", tmp_path / "d")[1], recs[1])
    bad = [rec_lib.Record(image=recs[0].image, width=20, height=10, image_id="b", boxes=[], meta={"raw": b"\0"}),
           rec_lib.Record(image=recs[0].image, width=20, height=10, image_id="c", boxes=[[5, 1, 4, 2]])]
    for i, r in enumerate(bad):
        rec_lib.write_records(tmp_path / f"bad{i}.arrayrecord", [r])
    with pytest.raises(rec_lib.InvalidRecordError, match=r"bad0.arrayrecord\[0\]: record \?:b: meta is not JSON"):
        tr.prepare([tmp_path / "bad0.arrayrecord"], tmp_path / "d")
    with pytest.raises(rec_lib.InvalidRecordError, match=r"record \?:c: inverted box 0: \[5.0, 1.0, 4.0, 2.0\]"):
        tr.prepare([tmp_path / "bad1.arrayrecord"], tmp_path / "d")
    assert os.listdir(tmp_path / "d") == ["sinvig_records"]  # nothing left of the failed ones
    assert os.listdir(tmp_path / "d" / "sinvig_records") == ["cups"]


# -- catalog datasets: tiny fakes with the catalog's feature specs, prepared with no download -------------

from tensorflow_datasets.datasets.ref_coco.ref_coco_dataset_builder import Builder as RefCocoBuilder  # noqa: E402


class _FakeRefCoco(RefCocoBuilder, skip_registration=True):
    """The catalog's ref_coco builder (its features, configs, version), fed two hand-made images."""

    name = "ref_coco"
    code_path = epath.Path(__file__)  # tensorflow/datasets#11212, as in data_pipelines/tfds_records.py
    pkg_dir_path = epath.Path(os.path.dirname(tfds.datasets.ref_coco.ref_coco_dataset_builder.__file__))

    def _split_generators(self, dl_manager):
        return {"train": self._generate_examples()}

    def _generate_examples(self):
        mask = io.BytesIO()
        Image.new("L", (40, 20)).save(mask, format="PNG")
        for i in range(2):
            anns = [{"id": 7, "area": 30, "bbox": tfds.features.BBox(0.1, 0.25, 0.5, 0.75), "label": 3},
                    {"id": 9, "area": 40, "bbox": tfds.features.BBox(0.2, 0.0, 1.0, 0.5), "label": 44}]
            obj = dict(anns[1], gt_box_index=1, mask=mask.getvalue(),
                       refexp=[{"refexp_id": 100 + i, "raw": "the left bowl"}, {"refexp_id": 200, "raw": "bowl left"}])
            yield i, {"image": _image(40, 20), "image/id": 1000 + i, "coco_annotations": anns, "objects": [obj]}


class _FakeCocoCaptions(tfds.core.GeneratorBasedBuilder, skip_registration=True):
    """coco_captions/2014 1.1.0's features (object_detection/coco.py + coco_captions.py; the catalog
    builder itself needs TensorFlow to be constructed)."""

    name = "coco_captions"
    VERSION = tfds.core.Version("1.1.0")
    BUILDER_CONFIGS = [tfds.core.BuilderConfig(name="2014")]
    code_path = epath.Path(__file__)
    pkg_dir_path = epath.Path(os.path.dirname(__file__))

    def _info(self):
        return tfds.core.DatasetInfo(builder=self, features=tfds.features.FeaturesDict({
            "image": tfds.features.Image(encoding_format="jpeg"),
            "image/filename": tfds.features.Text(),
            "image/id": np.int64,
            "objects": tfds.features.Sequence({
                "id": np.int64, "area": np.int64, "bbox": tfds.features.BBoxFeature(),
                "label": tfds.features.ClassLabel(num_classes=80), "is_crowd": np.bool_}),
            "captions": tfds.features.Sequence({"text": np.str_, "id": np.int64}),
        }))

    def _split_generators(self, dl_manager):
        return {"val": self._generate_examples()}

    def _generate_examples(self):
        yield 0, {"image": _image(30, 30), "image/filename": "COCO_val2014_0.jpg", "image/id": 5,
                  "objects": [{"id": 1, "area": 9, "bbox": tfds.features.BBox(0.0, 0.0, 0.5, 1.0), "label": 2,
                               "is_crowd": False}],
                  "captions": [{"text": "a green square", "id": 1}, {"text": "green", "id": 2}]}


@pytest.fixture(scope="module")
def catalog_dir(tmp_path_factory):
    """The two fakes prepared as TFDS would (features.json, dataset_info.json, ArrayRecord shards)."""
    from tensorflow_datasets.core.features import feature as feature_lib

    tfds.disable_progress_bar()
    d = tmp_path_factory.mktemp("catalog")
    with pytest.MonkeyPatch.context() as mp:
        # TFDS 4.9.10 serialises a nested Sequence (ref_coco's objects/refexp) through TensorInfo.dtype, a
        # TensorFlow dtype: without TensorFlow only writing it fails (reading is numpy). The numpy dtype
        # serialises the same; the records builder has no nested Sequence and needs no such help.
        mp.setattr(feature_lib.TensorInfo, "dtype", property(lambda self: self.np_dtype))
        for cls, config in ((_FakeRefCoco, "refcoco_unc"), (_FakeCocoCaptions, "2014")):
            cls(config=config, data_dir=str(d), file_format="array_record").download_and_prepare(
                download_dir=str(d / "downloads"))
    return str(d)


def test_ref_coco_adapter_gives_guesser_records(catalog_dir, tokenizer):
    reader = tr.TfdsRecords("tfds:ref_coco/refcoco_unc:train", catalog_dir)
    r = reader[1]
    assert (r.width, r.height, r.image_id, r.source, r.target, r.request) == (40, 20, "1001", "ref_coco/refcoco_unc",
                                                                             1, "the left bowl")
    np.testing.assert_allclose(r.boxes, [[10, 2, 30, 10], [0, 4, 20, 20]], atol=1e-5)
    assert [v["request"] for v in r.meta["variants"]] == ["the left bowl", "bowl left"]
    assert r.meta["refexp_ids"] == [101, 200]
    # as a mixture source, Guesser only: the batch's targets are the referred box
    c = common.base_config()
    c.model = ml_collections.ConfigDict({"image_size": 16, "max_enc_text_len": 64, "max_dec_len": 16})
    c.data.mixture = {"tfds:ref_coco/refcoco_unc:train": 1.0}
    c.data.source_tasks = {"tfds:ref_coco/refcoco_unc:train": {"guesser": 1.0}}
    c.data.tfds_data_dir, c.data.batch_size = catalog_dir, 4
    batch = next(ip.make_train_iterator(c, tokenizer, process_index=0, process_count=1))
    assert (batch["task_id"] == ip.TASK_IDS[Task.GUESSER]).all()
    np.testing.assert_allclose(batch["target_box"], [[0, 4, 20, 20]] * 4, atol=1e-5)
    assert sorted(batch["record_index"].tolist()) == [0, 0, 1, 1]


def test_coco_captions_adapter_gives_caption_records(catalog_dir):
    r = tr.TfdsRecords("tfds:coco_captions:val", catalog_dir)[0]  # its one prepared config is found
    assert (r.width, r.height, r.image_id, r.target, r.request, r.caption) == (30, 30, "5", -1, "", "a green square")
    assert r.meta["captions"] == ["a green square", "green"] and r.source == "coco_captions/2014"
    np.testing.assert_allclose(r.boxes, [[0, 0, 30, 15]], atol=1e-5)



def test_coco_captions_source_trains_captions(catalog_dir, tiny_world):
    # the tabletop config's pipeline (every task on, region and relation heads, length buckets) on the
    # captions alone: its one record gives caption examples, with no target
    c = tiny_train_config(tiny_world)
    c.data.mixture, c.data.source_tasks, c.data.tfds_data_dir = {"tfds:coco_captions:val": 1.0}, {}, catalog_dir
    c.model.region_heads = c.model.relation_head = True
    tok = Tokenizer.load(tiny_world["tokenizer"])
    it = ip.make_train_iterator(c, tok, process_index=0, process_count=1)
    want = [*tok.encode("a green square"), EOS_ID]
    for batch in (next(it), next(it)):
        assert (batch["task_id"] == ip.TASK_IDS[Task.CAPTION]).all() and not batch["target_box"].any()
        assert (batch["target_cell"] == -1).all() and (batch["region_bins"][:, :, 0] >= 0).sum(1).tolist() == [1] * 8
        for row, mask in zip(batch["dec_targets"], batch["dec_mask"], strict=True):
            assert row[: int(mask.sum())].tolist() == want
    assert it.counters["unlabeled"] == it.counters["invalid"] == 0
    (ev,) = ip.make_eval_batches(c, tok, "tfds:coco_captions:val", tasks=("caption", "guesser"), batch_size=2)
    assert ev["valid"].tolist() == [True, False] and int(ev["task_id"][0]) == ip.TASK_IDS[Task.CAPTION]
    # with the dialogue tasks alone, the source has nothing to give: an error naming it
    c.data.source_tasks = {"tfds:coco_captions:val": {"guesser": 1.0, "questioner": 1.0}}
    with pytest.raises(ip.NoValidRecordError, match=r"'tfds:coco_captions:val' .* skipped, the last as unlabeled"):
        next(ip.make_train_iterator(c, tok, process_index=0, process_count=1))

def test_clear_errors_for_unknown_names_splits_and_dirs(prepared, catalog_dir, tmp_path):
    d = prepared["data_dir"]
    cases = [
        ("tfds:nope:train", d, r"no TFDS dataset 'nope' in .* \(prepared there: sinvig_records\)"),
        ("tfds:sinvig_records/other:train", d, r"no prepared config 'other' of 'sinvig_records' .* tiny\)"),
        ("tfds:sinvig_records/tiny:test", d, r"tfds:sinvig_records/tiny:test in .*: Unknown split 'test'"),
        ("tfds:sinvig_records/tiny:train", str(tmp_path / "missing"), r"data dir .*missing does not exist"),
        ("tfds:ref_coco", catalog_dir, r"not a TFDS key: expected tfds:NAME\[/CONFIG\]:SPLIT"),
        ("tfds:mnist:train", str(tmp_path), r"no adapter from TFDS dataset 'mnist' to Records"),
        ("tfds:ref_coco:train", catalog_dir, None),  # its one prepared config is taken
    ]
    os.makedirs(tmp_path / "mnist" / "3.0.1")
    (tmp_path / "mnist" / "3.0.1" / "dataset_info.json").write_text("{}")  # prepared, as far as a listing tells
    for key, data_dir, pattern in cases:
        if pattern is None:
            assert len(tr.TfdsRecords(key, data_dir)) == 2
            continue
        with pytest.raises(tr.TfdsSourceError, match=pattern):
            tr.TfdsRecords(key, data_dir)
    assert len(tr.TfdsRecords("tfds:sinvig_records/tiny:train[:10]", d)) == 10  # a TFDS slice
    # through the pipeline: the same error, before any batch
    c = tiny_train_config({"dir": str(tmp_path), "tokenizer": ""})
    c.data.mixture, c.data.source_tasks, c.data.tfds_data_dir = {"tfds:sinvig_records/tiny:test": 1.0}, {}, d
    with pytest.raises(tr.TfdsSourceError, match="Unknown split 'test'"):
        ip.make_train_iterator(c, None, process_index=0, process_count=1)
    # a file and its TFDS copy would draw the same shuffles: refused, naming both
    c.data.dir = os.path.dirname(prepared["files"]["train"])
    c.data.mixture = {"train": 1.0, "tfds:sinvig_records/tiny:train": 1.0}
    with pytest.raises(ValueError, match="sources 'tfds:sinvig_records/tiny:train' and 'train' would be shuffled"):
        ip.make_train_iterator(c, None, process_index=0, process_count=1)
