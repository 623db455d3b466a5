"""The grain input pipeline: task examples, fixed shapes, mixtures, sharding, resumable state, bad records."""

import io
import json
import logging

import ml_collections
import numpy as np
import pytest
from PIL import Image

from configs import common
from data_pipelines import records as rec_lib
from sinvig_jax import input_pipeline as ip
from sinvig_jax import prompts
from sinvig_jax import tokenizer as tk
from sinvig_jax.prompts import Task

S, L, T = 32, 160, 32  # image size, encoder / decoder lengths
TURNS = [("do you mean the red one", "no the blue one"), ("the big one", "yes the big one"),
         ("on the left", "yes on the left")]


def _png(w=24, h=16, fmt="PNG") -> bytes:
    img = Image.new("RGB", (w, h), (200, 30, 30))
    img.paste((20, 40, 220), (w // 2, 0, w, h))
    buf = io.BytesIO()
    img.save(buf, format=fmt)
    return buf.getvalue()


def _record(i=0, *, source="a", turns=TURNS, caption="a red cup and a blue bowl on the table", **kw):
    fields = dict(image=_png(), width=24, height=16, image_id=str(i), boxes=[[2, 2, 10, 8], [12, 4, 22, 14]],
                  labels=["cup", "bowl"], target=1, request="give me the bowl please", turns=list(turns),
                  caption=caption, source=source)
    fields.update(kw)
    return rec_lib.Record(**fields)


def _config(data_dir, mixture, *, tasks=None, batch=8, workers=0, seed=0):
    c = common.base_config()
    c.model = ml_collections.ConfigDict({"image_size": S, "max_enc_text_len": L, "max_dec_len": T})
    c.data.dir = str(data_dir)
    c.data.mixture = mixture
    if tasks is not None:
        c.data.tasks = tasks
    c.data.batch_size = batch
    c.data.num_workers = workers
    c.data.shuffle_seed = seed
    return c


def _write(path, n, source, **kw):
    rec_lib.write_records(path, [_record(i, source=source, turns=TURNS[: i % 4], **kw) for i in range(n)])


def _squash(s: str) -> str:
    return "".join(s.split())  # sentencepiece pieces decode with extra spaces between utterances


def _enc_text(tok, ex):
    return _squash(tok.decode(ex["enc_tokens"][1:]))  # drop BOS: decode stops at the closing EOS


def _ctx(*utts):
    return '#context:"' + " ".join(utts) + '"'


def _take(it, n):
    return [next(it) for _ in range(n)]


def _equal(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


# -- task examples -------------------------------------------------------------------------------
def test_every_task_has_the_right_prompt_and_target(tokenizer, tmp_path):
    rec = _record()
    cfg = _config(tmp_path, {}, tasks={t.value: 1.0 for t in Task})
    exs = ip.expand_record(rec, tokenizer, cfg, np.random.default_rng(0))
    by_task = {}
    for ex in exs:
        by_task.setdefault(ip.TASKS[int(ex["task_id"])], []).append(ex)
    assert {t: len(v) for t, v in by_task.items()} == {t: 2 if t == Task.STOP else 1 for t in Task}
    bins = tk.box_to_bins([12, 4, 22, 14], 24, 16)  # the ORIGINAL image size
    req = "human: give me the bowl please"

    def turns_text(k):
        return [f"agent: {q} human: {a}" for q, a in TURNS[:k]]

    (q,) = by_task[Task.QUESTIONER]
    k = int(q["turn"])
    assert 0 <= k < 3
    assert _enc_text(tokenizer, q) == _squash("#instruction: be helpful, and ask for clarification if unsure.\n"
                                              + _ctx(req, *turns_text(k)))
    assert tokenizer.decode(q["dec_targets"]) == TURNS[k][0]

    (g,) = by_task[Task.GUESSER]
    assert int(g["turn"]) == 3
    assert _enc_text(tokenizer, g) == _squash("#instruction: be helpful, and output bounding box only.\n"
                                              + _ctx(req, *turns_text(3)))
    n = int(g["dec_mask"].sum())
    np.testing.assert_array_equal(g["dec_targets"][:n], [*(bins + tk.BIN_OFFSET), tk.EOS_ID])

    (oa,) = by_task[Task.ORACLE_ANSWER]
    k = int(oa["turn"])
    assert _enc_text(tokenizer, oa) == _squash(
        "#instruction: be helpful, and answer questions.\n" + _ctx(req, *turns_text(k), f"agent: {TURNS[k][0]}")
        + "\n#region: " + tk.bins_text(bins))
    assert tokenizer.decode(oa["dec_targets"]) == TURNS[k][1]

    (orq,) = by_task[Task.ORACLE_REQUEST]
    assert _enc_text(tokenizer, orq) == _squash("#instruction: be helpful, and answer questions.\n" + _ctx()
                                                + "\n#region: " + tk.bins_text(bins))
    assert tokenizer.decode(orq["dec_targets"]) == "give me the bowl please"

    (cap,) = by_task[Task.CAPTION]
    assert _enc_text(tokenizer, cap) == _squash("#instruction: what do you see?")
    assert tokenizer.decode(cap["dec_targets"]) == rec.caption

    (det,) = by_task[Task.DETECTION]  # every object, left to right: cup (x0 = 2) then bowl (x0 = 12)
    assert _enc_text(tokenizer, det) == _squash("#instruction: what are the objects in the image?")
    cup = tk.box_to_bins([2, 2, 10, 8], 24, 16)
    want = [*tokenizer.encode("cup"), *(cup + tk.BIN_OFFSET), *tokenizer.encode("bowl"), *(bins + tk.BIN_OFFSET),
            tk.EOS_ID]
    np.testing.assert_array_equal(det["dec_targets"][: int(det["dec_mask"].sum())], want)
    short = prompts.encode_target(tokenizer, Task.DETECTION, prompts.detection_target(["cup", "bowl"],
                                                                                      [cup, bins]), len(want))
    assert list(short[1:]) == [*want[: len(tokenizer.encode("cup")) + 4], tk.EOS_ID]  # cut after whole objects

    yes, no = sorted(by_task[Task.STOP], key=lambda e: -int(e["turn"]))
    assert int(yes["turn"]) == 3 and tokenizer.decode(yes["dec_targets"]) == "yes"
    assert int(no["turn"]) < 3 and tokenizer.decode(no["dec_targets"]) == "no"
    assert _enc_text(tokenizer, no) == _squash("#instruction: is it clear?\n" + _ctx(req, *turns_text(int(no["turn"]))))

    for ex in exs:  # teacher forcing: targets are the inputs shifted left, BOS first, EOS last
        n = int(ex["dec_mask"].sum())
        assert ex["dec_inputs"][0] == tk.BOS_ID and ex["dec_targets"][n - 1] == tk.EOS_ID
        np.testing.assert_array_equal(ex["dec_targets"][: n - 1], ex["dec_inputs"][1:n])
        assert not ex["dec_inputs"][n:].any() and not ex["dec_targets"][n:].any()
        np.testing.assert_array_equal(ex["target_box"], [12, 4, 22, 14])
        np.testing.assert_array_equal(ex["image_size"], [24, 16])


def test_record_without_turns_skips_turn_tasks_and_weight_zero_disables_a_task(tokenizer, tmp_path):
    cfg = _config(tmp_path, {}, tasks={t.value: 1.0 for t in Task} | {"caption": 0.0})
    exs = ip.expand_record(_record(turns=[]), tokenizer, cfg, np.random.default_rng(0))
    assert sorted(ip.TASKS[int(e["task_id"])].value for e in exs) == ["detection", "guesser", "oracle_request", "stop"]
    (stop,) = [e for e in exs if ip.TASKS[int(e["task_id"])] == Task.STOP]
    assert tokenizer.decode(stop["dec_targets"]) == "yes"
    # sampling (training) never picks a task the record cannot give or a disabled one
    rng = np.random.default_rng(1)
    picked = {ip.TASKS[int(ip.sample_example(_record(turns=[]), tokenizer, cfg, rng)["task_id"])] for _ in range(60)}
    assert picked == {Task.DETECTION, Task.GUESSER, Task.ORACLE_REQUEST, Task.STOP}
    with pytest.raises(ValueError, match="unknown task 'nonsense'"):
        ip.task_weights(_config(tmp_path, {}, tasks={"nonsense": 1.0}))


def test_sampling_follows_task_weights(tokenizer, tmp_path):
    cfg = _config(tmp_path, {}, tasks={"guesser": 3.0, "stop": 1.0})
    rng = np.random.default_rng(0)
    tasks = [int(ip.sample_example(_record(), tokenizer, cfg, rng)["task_id"]) for _ in range(400)]
    share = np.mean(np.asarray(tasks) == ip.TASK_IDS[Task.GUESSER])
    assert abs(share - 0.75) < 0.07, share


def test_preprocess_image_warps_to_square_in_range():
    for data in (_png(40, 20), _png(40, 20, "JPEG"), Image.open(io.BytesIO(_png(40, 20)))):
        x = ip.preprocess_image(data, S)
        assert x.shape == (S, S, 3) and x.dtype == np.float32
        assert x.min() >= -1.0 and x.max() <= 1.0
        np.testing.assert_allclose(x[S // 2, 2], np.array([200, 30, 30]) / 127.5 - 1, atol=0.05)  # left: red
        np.testing.assert_allclose(x[S // 2, -3], np.array([20, 40, 220]) / 127.5 - 1, atol=0.05)  # right: blue
    white = io.BytesIO()
    Image.new("RGB", (5, 7), (255, 255, 255)).save(white, format="PNG")
    np.testing.assert_array_equal(ip.preprocess_image(white.getvalue(), 4), np.ones((4, 4, 3), np.float32))


# -- batches -------------------------------------------------------------------------------------
def test_batch_shapes_dtypes_and_images(tokenizer, tmp_path):
    _write(tmp_path / "a.arrayrecord", 12, "a")
    it = ip.make_train_iterator(_config(tmp_path, {"a": 1.0}), tokenizer, process_index=0, process_count=1)
    assert isinstance(it, ip.grain.DatasetIterator)
    want = {"image": ((8, S, S, 3), np.float32), "enc_tokens": ((8, L), np.int32), "dec_inputs": ((8, T), np.int32),
            "dec_targets": ((8, T), np.int32), "dec_mask": ((8, T), np.float32), "task_id": ((8,), np.int32),
            "turn": ((8,), np.int32), "target_box": ((8, 4), np.float32), "image_size": ((8, 2), np.int32),
            "source_id": ((8,), np.int32), "record_index": ((8,), np.int32), "valid": ((8,), np.bool_)}
    for batch in _take(it, 3):
        assert {k: (v.shape, v.dtype) for k, v in batch.items()} == want
        assert batch["image"].min() >= -1 and batch["image"].max() <= 1 and batch["image"].std() > 0.3
        assert (batch["enc_tokens"][:, 0] == tk.BOS_ID).all() and batch["valid"].all()
        np.testing.assert_array_equal(batch["dec_mask"], batch["dec_targets"] != 0)
    assert it.counters["examples"] == 24 and it.counters["invalid"] == 0


def test_mixture_index_proportions_and_epochs():
    # weights are epochs per round: shares w_i * len_i / sum = 50 : 20
    index = ip.mixture_index([50, 200], [1.0, 0.1], [7, 8])
    items = np.stack([index[i] for i in range(10_000)])
    share = np.mean(items[:, 0] == 1)
    assert abs(share - 20 / 70) < 0.02, share
    a = items[items[:, 0] == 0]
    for epoch in range(3):  # each epoch of source 0 is a fresh permutation of all its records
        assert sorted(a[epoch * 50:(epoch + 1) * 50, 1]) == list(range(50))
        assert (a[epoch * 50:(epoch + 1) * 50, 2] == epoch).all()
    assert (a[:50, 1] != a[50:100, 1]).any()
    b = items[items[:, 0] == 1]
    assert sorted(b[:200, 1]) == list(range(200))  # the 0.1 source is covered once every 10 rounds


def test_mixture_proportions_in_batches_and_weight_zero(tokenizer, tmp_path, caplog):
    _write(tmp_path / "gen.arrayrecord", 30, "gen")
    _write(tmp_path / "other.arrayrecord", 60, "other")
    cfg = _config(tmp_path, {"gen": 1.0, "other": 0.1, "missing": 0.0}, tasks={"guesser": 1.0}, batch=50)
    with caplog.at_level(logging.INFO, logger="sinvig_jax.input_pipeline"):
        it = ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)
    # the share each source gets is logged: weights are epochs, so it depends on the files' sizes
    assert "gen 30 records x 1 = 83.3% of examples, other 60 records x 0.1 = 16.7%" in caplog.text
    src = np.concatenate([b["source_id"] for b in _take(it, 20)])
    assert it.sources == [("gen", 1.0, 30), ("other", 0.1, 60)]  # weight 0: dropped, its file never opened
    assert abs(np.mean(src == 1) - 6 / 36) < 0.02
    off = _config(tmp_path, {"gen": 0.0, "other": 1.0}, tasks={"guesser": 1.0})
    batch = next(ip.make_train_iterator(off, tokenizer, process_index=0, process_count=1))
    assert (batch["source_id"] == 0).all() and it.sources[1][0] == "other"
    with pytest.raises(ValueError, match="enables no source"):
        ip.make_train_iterator(_config(tmp_path, {"gen": 0.0}), tokenizer, process_index=0, process_count=1)


def test_source_tasks_override_the_task_weights_per_source(tokenizer, tmp_path):
    _write(tmp_path / "dial.arrayrecord", 30, "dial")
    _write(tmp_path / "refer.arrayrecord", 30, "refer")
    cfg = _config(tmp_path, {"dial": 1.0, "refer": 1.0}, batch=60)
    cfg.data.source_tasks = {"refer": {"guesser": 1.0}}
    it = ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)
    b = [x for x in _take(it, 4)]
    src, task = np.concatenate([x["source_id"] for x in b]), np.concatenate([x["task_id"] for x in b])
    guesser = ip.TASK_IDS[Task.GUESSER]
    assert (task[src == 1] == guesser).all()  # refer: grounding only
    assert len(set(task[src == 0].tolist())) >= 4  # dial: every task of data.tasks
    cfg.data.source_tasks = {"nope": {"guesser": 1.0}}
    with pytest.raises(ValueError, match="not mixture sources"):
        ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)
    # a source listed at weight 0 (off, its file need not exist) may keep its task weights
    cfg.data.mixture = {**dict(cfg.data.mixture), "off": 0.0}
    cfg.data.source_tasks = {"refer": {"guesser": 1.0}, "off": {"guesser": 1.0}}
    assert len(_take(ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1), 1)) == 1
    cfg.data.source_tasks = {"refer": {"guesser": 0.0}}
    with pytest.raises(ValueError, match="no task enabled for mixture source 'refer'"):
        ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)


def test_deterministic_and_seed_dependent(tokenizer, tmp_path):
    _write(tmp_path / "a.arrayrecord", 20, "a")
    make = lambda seed: ip.make_train_iterator(_config(tmp_path, {"a": 1.0}, seed=seed), tokenizer,
                                               process_index=0, process_count=1)
    for x, y in zip(_take(make(0), 3), _take(make(0), 3), strict=True):
        _equal(x, y)
    other = np.concatenate([b["record_index"] for b in _take(make(1), 2)])
    assert (other != np.concatenate([b["record_index"] for b in _take(make(0), 2)])).any()


def test_state_restores_the_next_batch(tokenizer, tmp_path):
    _write(tmp_path / "a.arrayrecord", 10, "a")
    rec_lib.write_records(tmp_path / "b.arrayrecord", [_record(0, source="b", image=b"not a png")]
                          + [_record(i, source="b") for i in range(1, 6)])
    cfg = _config(tmp_path, {"a": 1.0, "b": 1.0}, batch=4)
    it = ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)
    _take(it, 5)  # crosses epoch boundaries of both sources
    state = json.loads(json.dumps(it.get_state()))  # JSON-able, as grain's orbax handler stores it
    want = next(it)
    again = ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)
    again.set_state(state)
    assert again.counters == state["counters"] and again.counters["invalid"] >= 1
    _equal(next(again), want)


def test_state_refused_on_changed_files_and_kept_on_identical_ones(tokenizer, tmp_path):
    _write(tmp_path / "a.arrayrecord", 10, "a")
    _write(tmp_path / "b.arrayrecord", 6, "b")
    cfg = _config(tmp_path, {"a": 1.0, "b": 1.0}, batch=4)
    it = ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)
    _take(it, 3)
    state = json.loads(json.dumps(it.get_state()))
    want = next(it)
    size_a = (tmp_path / "a.arrayrecord").stat().st_size

    _write(tmp_path / "a.arrayrecord", 10, "a")  # rewritten byte for byte (a regenerated world): resumes
    again = ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)
    again.set_state(state)
    _equal(next(again), want)

    _write(tmp_path / "a.arrayrecord", 12, "a")  # grown: the saved position indexes another shuffle
    grown = ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)
    with pytest.raises(ValueError, match=rf"training data changed .*a: 10 records in {size_a} bytes then, "
                                         r"12 records in \d+ bytes now\): resuming would read other batches"):
        grown.set_state(state)
    assert "b:" not in str(pytest.raises(ValueError, grown.set_state, state).value)  # only what changed

    _write(tmp_path / "a.arrayrecord", 10, "c")  # other records of the same count and size: the content tells
    assert (tmp_path / "a.arrayrecord").stat().st_size == size_a
    other = ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)
    with pytest.raises(ValueError, match=rf"a: 10 records in {size_a} bytes with sampled sha256 [0-9a-f]{{16}} then"):
        other.set_state(state)
    no_digest = json.loads(json.dumps(state))  # a state saved before the fingerprint: size checks only
    for entry in no_digest["files"].values():
        del entry["sample_sha256"]
    other.set_state(no_digest)
    older = {k: v for k, v in state.items() if k != "files"}  # a state saved before the files were recorded
    grown.set_state(older)


def test_grain_orbax_handler_round_trip(tokenizer, tmp_path):
    from etils import epath

    _write(tmp_path / "a.arrayrecord", 10, "a")
    cfg = _config(tmp_path, {"a": 1.0}, batch=4)
    it = ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)
    _take(it, 2)
    ckpt = epath.Path(tmp_path / "ckpt")
    ckpt.mkdir()
    ip.grain.checkpoint.CheckpointHandler().save(ckpt, item=it)
    want = next(it)
    again = ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)
    ip.grain.checkpoint.CheckpointHandler().restore(ckpt, item=again)
    _equal(next(again), want)


def test_worker_processes_resume_exactly(tokenizer, tmp_path):
    _write(tmp_path / "a.arrayrecord", 10, "a")
    cfg = _config(tmp_path, {"a": 1.0}, batch=4, workers=1)
    it = ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)
    first = _take(it, 3)
    state = it.get_state()
    want = next(it)
    it.close()
    in_process = ip.make_train_iterator(_config(tmp_path, {"a": 1.0}, batch=4), tokenizer,
                                        process_index=0, process_count=1)
    for x, y in zip(first, _take(in_process, 3), strict=True):  # one worker reads exactly what the main process would
        _equal(x, y)
    again = ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)
    again.set_state(state)
    _equal(next(again), want)
    again.close()


def test_process_shards_are_disjoint_and_cover_the_stream(tokenizer, tmp_path):
    _write(tmp_path / "a.arrayrecord", 40, "a")
    cfg = _config(tmp_path, {"a": 1.0}, batch=8)
    whole = np.concatenate([b["record_index"] for b in _take(ip.make_train_iterator(
        cfg, tokenizer, process_index=0, process_count=1), 2)])
    shards = []
    for p in range(2):
        batches = _take(ip.make_train_iterator(cfg, tokenizer, process_index=p, process_count=2), 2)
        assert batches[0]["image"].shape[0] == 4  # global batch / process count
        shards.append(set(np.concatenate([b["record_index"] for b in batches]).tolist()))
    assert not shards[0] & shards[1]
    assert shards[0] | shards[1] == set(whole.tolist())
    with pytest.raises(ValueError, match="not divisible"):
        ip.make_train_iterator(_config(tmp_path, {"a": 1.0}, batch=6), tokenizer, process_index=0, process_count=4)


def test_corrupt_records_are_skipped_counted_and_named(tokenizer, tmp_path, caplog):
    bad = [
        _record(100, image=b"\x89PNG\r\n\x1a\n garbage", image_id="bad_png"),
        _record(101, boxes=[[2, 2, 10, 8], [12, 4, 40, 14]], image_id="outside"),
        _record(102, turns=[("which one", "")], image_id="empty_turn"),
        _record(103, target=-1, request="", turns=[], caption="", image_id="unlabeled"),  # detection is off
    ]
    good = [_record(i) for i in range(6)]
    rec_lib.write_records(tmp_path / "a.arrayrecord", good[:3] + bad + good[3:])
    for r in bad[:3]:
        with pytest.raises(rec_lib.InvalidRecordError, match=r.name):
            ip.expand_record(r, tokenizer, _config(tmp_path, {}), np.random.default_rng(0))
    cfg = _config(tmp_path, {"a": 1.0}, batch=4)
    with caplog.at_level(logging.WARNING, logger=ip.__name__):
        it = ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)
        batches = _take(it, 3)  # 12 good examples: all of epoch 0 has been read
    seen = set(np.concatenate([b["record_index"] for b in batches]).tolist())
    assert seen == {0, 1, 2, 7, 8, 9}
    assert it.counters["invalid"] >= 3 and it.counters["unlabeled"] >= 1 and it.counters["examples"] == 12
    for name in ("a:bad_png", "a:outside", "a:empty_turn", "a:unlabeled"):
        assert name in caplog.text, name



# -- records without a target --------------------------------------------------------------------
UNLABELED = dict(target=-1, request="", turns=[])


def _tasks_of(exs):
    return sorted(ip.TASKS[int(e["task_id"])].value for e in exs)


def test_records_without_a_target_give_only_the_target_free_tasks(tokenizer, tmp_path):
    cfg = _config(tmp_path, {}, tasks={t.value: 1.0 for t in Task})
    rng = lambda: np.random.default_rng(0)  # noqa: E731
    labeled = {ip.TASKS[int(e["task_id"])]: e for e in ip.expand_record(_record(), tokenizer, cfg, rng())}
    captioned = _record(**UNLABELED, labels=[])
    pool = _record(**UNLABELED, caption="")  # boxes and labels: detection data
    for rec, task in ((captioned, Task.CAPTION), (pool, Task.DETECTION)):
        (ex,) = ip.expand_record(rec, tokenizer, cfg, rng())
        assert ip.TASKS[int(ex["task_id"])] == task
        np.testing.assert_array_equal(ex["target_box"], np.zeros(4, np.float32))
        for k in ex.keys() - {"target_box"}:  # the labeled record's example of that task, but for the target
            np.testing.assert_array_equal(ex[k], labeled[task][k], err_msg=k)
        (drawn,) = {int(ip.sample_example(rec, tokenizer, cfg, np.random.default_rng(i))["task_id"]) for i in range(20)}
        assert drawn == ip.TASK_IDS[task]
    both = _record(**UNLABELED)
    assert _tasks_of(ip.expand_record(both, tokenizer, cfg, rng())) == ["caption", "detection"]
    # no request or dialogue is validated where none is used
    odd = _record(target=-1, request="", turns=[("which one", "")], labels=[])
    assert _tasks_of(ip.expand_record(odd, tokenizer, cfg, rng())) == ["caption"]
    with pytest.raises(rec_lib.InvalidRecordError, match="empty question or answer"):
        ip.expand_record(_record(turns=[("which one", "")]), tokenizer, cfg, rng())  # a labeled one still is
    # a box is still checked
    with pytest.raises(rec_lib.InvalidRecordError, match="lies outside"):
        ip.expand_record(_record(**UNLABELED, boxes=[[2, 2, 10, 8], [12, 4, 40, 14]]), tokenizer, cfg, rng())


def test_unlabeled_records_giving_no_enabled_task_are_still_rejected(tokenizer, tmp_path):
    dialogue = {t.value: 1.0 for t in Task if t not in (Task.CAPTION, Task.DETECTION)}
    cfg = _config(tmp_path, {}, tasks=dialogue)
    for rec in (_record(**UNLABELED, caption="", labels=[]), _record(**UNLABELED), _record(**UNLABELED, caption="")):
        for make in (ip.expand_record, ip.sample_example):
            with pytest.raises(rec_lib.InvalidRecordError, match=f"{rec.name}: unlabeled"):
                make(rec, tokenizer, cfg, np.random.default_rng(0))
    # detection on: a pool record without labels gives nothing; with labels it is detection data
    cfg = _config(tmp_path, {}, tasks=dialogue | {"detection": 1.0})
    with pytest.raises(rec_lib.InvalidRecordError, match="unlabeled"):
        ip.sample_example(_record(**UNLABELED, caption="", labels=[]), tokenizer, cfg, np.random.default_rng(0))
    ex = ip.sample_example(_record(**UNLABELED, caption=""), tokenizer, cfg, np.random.default_rng(0))
    assert int(ex["task_id"]) == ip.TASK_IDS[Task.DETECTION]
    # a mixture of such a pool under dialogue tasks is an error naming it, as before
    rec_lib.write_records(tmp_path / "pool.arrayrecord", [_record(i, **UNLABELED, caption="") for i in range(5)])
    it = ip.make_train_iterator(_config(tmp_path, {"pool": 1.0}, tasks=dialogue, batch=2), tokenizer,
                                process_index=0, process_count=1)
    with pytest.raises(ip.NoValidRecordError, match=r"'pool' .* all of its 5 records were skipped, the last as unlab"):
        next(it)


def test_caption_only_source_trains_caption_examples_only(tokenizer, tmp_path):
    captions = [f"a red cup and {n} blue bowls" for n in ("one", "two", "three", "four", "five", "six")]
    rec_lib.write_records(tmp_path / "cap.arrayrecord", [
        _record(i, source="cap", **UNLABELED, labels=[], caption=c, **({"boxes": []} if i % 2 else {}))
        for i, c in enumerate(captions)])  # half of them with no boxes at all
    _write(tmp_path / "a.arrayrecord", 6, "a")
    it = ip.make_train_iterator(_config(tmp_path, {"cap": 1.0}, batch=6), tokenizer, process_index=0,
                                process_count=1)  # the default tasks: dialogue ones and caption
    for batch in _take(it, 2):
        assert (batch["task_id"] == ip.TASK_IDS[Task.CAPTION]).all() and (batch["turn"] == 0).all()
        assert not batch["target_box"].any()
        assert sorted(tokenizer.decode(t) for t in batch["dec_targets"]) == sorted(captions)
    assert it.counters == {"examples": 12, "invalid": 0, "unlabeled": 0, "no_task": 0}
    # beside a dialogue source: its rows alone are captions; the dialogue rows keep their targets
    it = ip.make_train_iterator(_config(tmp_path, {"a": 1.0, "cap": 1.0}, batch=12), tokenizer, process_index=0,
                                process_count=1)
    batch = next(it)
    cap = batch["source_id"] == 1
    assert cap.sum() == 6 and (batch["task_id"][cap] == ip.TASK_IDS[Task.CAPTION]).all()
    assert len(set(batch["task_id"][~cap].tolist())) > 1
    np.testing.assert_array_equal(batch["target_box"][~cap], [[12, 4, 22, 14]] * 6)
    # evaluation: the caption examples of the source; a task needing a target finds none
    (ev,) = ip.make_eval_batches(_config(tmp_path, {}, batch=8), tokenizer, "cap", tasks=("caption", "guesser"))
    assert ev["valid"].tolist() == [True] * 6 + [False] * 2 and ev["record_index"][:6].tolist() == list(range(6))
    assert [tokenizer.decode(t) for t in ev["dec_targets"][:6]] == captions
    with pytest.raises(ValueError, match=r"no eval examples for tasks \['guesser'\]"):
        ip.make_eval_batches(_config(tmp_path, {}, batch=8), tokenizer, "cap", tasks=("guesser",))


def test_region_targets_of_a_record_without_a_target(tokenizer):
    c = _config(".", {}, tasks={"caption": 1.0, "detection": 1.0})
    c.model.resnet_stages, c.model.region_heads = 2, True
    rng = np.random.default_rng(0)
    labeled = ip.expand_record(_record(), tokenizer, c, rng)
    exs = ip.expand_record(_record(**UNLABELED), tokenizer, c, rng)
    assert _tasks_of(exs) == ["caption", "detection"]
    for ex, want in zip(exs, labeled, strict=True):  # the objects' targets as the labeled record's, no pointer
        assert int(ex["target_cell"]) == -1
        for k in ip.REGION_KEYS:
            np.testing.assert_array_equal(ex[k], want[k], err_msg=k)
    # a caption alone (no boxes: COCO captions): its caption, with empty region targets
    c.model.relation_head = True
    (ex,) = ip.expand_record(_record(**UNLABELED, boxes=[], labels=[]), tokenizer, c, rng)
    assert _tasks_of([ex]) == ["caption"] and int(ex["target_cell"]) == -1
    assert not ex["region_words"].any() and (ex["region_bins"] == -1).all() and (ex["region_cands"] == -1).all()

# -- length buckets ------------------------------------------------------------------------------
ENC_SIZES, DEC_SIZES = (32, 48, 64, 96), (4, 8)


def _bucketed(data_dir, *, window=3, batch=4, workers=0):
    rec_lib.write_records(data_dir / "b.arrayrecord", [_record(0, source="b", image=b"not a png")]
                          + [_record(i, source="b", turns=TURNS[: i % 4]) for i in range(1, 6)])
    _write(data_dir / "a.arrayrecord", 10, "a")
    c = _config(data_dir, {"a": 1.0, "b": 1.0}, batch=batch, workers=workers)
    c.data.length_buckets, c.data.dec_length_buckets, c.data.bucket_window = ENC_SIZES, DEC_SIZES, window
    return c


def _examples(batches):
    """Multiset of (source, record, task, turn, enc text ids, decoder target ids) over batches."""
    out = []
    for b in batches:
        for i in range(len(b["task_id"])):
            enc, dec = b["enc_tokens"][i], b["dec_targets"][i]
            out.append((int(b["source_id"][i]), int(b["record_index"][i]), int(b["task_id"][i]), int(b["turn"][i]),
                        tuple(enc[enc != 0].tolist()), tuple(dec[dec != 0].tolist())))
    return sorted(out)


def test_length_buckets_cut_each_batch_to_its_bucket_and_keep_every_example(tokenizer, tmp_path):
    cfg = _bucketed(tmp_path)
    it = ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)
    batches = _take(it, 12)  # 4 windows of 3 batches
    enc_sizes, dec_sizes = (*ENC_SIZES, L), (*DEC_SIZES, T)
    for b in batches:
        enc_w, dec_w = b["enc_tokens"].shape[1], b["dec_inputs"].shape[1]
        enc_len = ip._lengths(b["enc_tokens"]).max()
        dec_len = max(ip._lengths(b["dec_inputs"]).max(), ip._lengths(b["dec_targets"]).max())
        assert enc_w == min(s for s in enc_sizes if s >= enc_len), (enc_w, enc_len)
        assert dec_w == min(s for s in dec_sizes if s >= dec_len), (dec_w, dec_len)
        assert b["dec_targets"].shape == b["dec_mask"].shape == (4, dec_w)
        np.testing.assert_array_equal(b["dec_mask"], b["dec_targets"] != 0)
        assert b["image"].shape == (4, S, S, 3) and b["target_box"].shape == (4, 4)
    assert len({(b["enc_tokens"].shape[1], b["dec_inputs"].shape[1]) for b in batches}) >= 3
    # The same examples as the unbucketed stream over the same 12 batches, no token cut; same counts.
    cfg.data.bucket_window = 0
    plain = ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)
    want = _take(plain, 12)
    assert _examples(batches) == _examples(want)
    assert it.counters == plain.counters and it.counters["invalid"] >= 1
    # Each window holds the examples of the same 3 unbucketed batches, reordered: every batch's rows
    # sorted by (decoder bucket, encoder length).
    windows = [_examples(batches[w * 3:(w + 1) * 3]) for w in range(4)]
    assert windows == [_examples(want[w * 3:(w + 1) * 3]) for w in range(4)]
    assert any(_examples([x]) != _examples([y]) for x, y in zip(batches, want, strict=True))
    for b in batches:
        dec_len = np.maximum(ip._lengths(b["dec_inputs"]), ip._lengths(b["dec_targets"]))
        key = list(zip(np.searchsorted(dec_sizes, dec_len).tolist(), ip._lengths(b["enc_tokens"]).tolist(),
                       strict=True))
        assert key == sorted(key)
    again = _take(ip.make_train_iterator(_bucketed(tmp_path), tokenizer, process_index=0, process_count=1), 12)
    for x, y in zip(batches, again, strict=True):  # deterministic
        _equal(x, y)


def test_batch_shapes_pad_rare_pairs_into_the_listed_ones(tokenizer, tmp_path):
    cfg = _bucketed(tmp_path)
    free = _take(ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1), 12)
    cfg.data.batch_shapes = ((32, 8), (64, 32))
    allowed = ip.batch_shapes(cfg)
    assert allowed == ((32, 8), (64, 32), (L, T))  # the maximal pair is always there
    got = _take(ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1), 12)
    enc_sizes, dec_sizes = (*ENC_SIZES, L), (*DEC_SIZES, T)
    for b, f in zip(got, free, strict=True):
        enc_w, dec_w = b["enc_tokens"].shape[1], b["dec_inputs"].shape[1]
        need = (f["enc_tokens"].shape[1], f["dec_inputs"].shape[1])  # the batch's own buckets
        assert need[0] in enc_sizes and need[1] in dec_sizes
        fits = [s for s in allowed if s[0] >= need[0] and s[1] >= need[1]]
        assert (enc_w, dec_w) == min(fits, key=lambda s: (s[0] + s[1], s[0])), (need, enc_w, dec_w)
        assert b["dec_targets"].shape[1] == b["dec_mask"].shape[1] == dec_w
        assert _examples([b]) == _examples([f])  # the same rows, only padded wider
    shapes = {(b["enc_tokens"].shape[1], b["dec_inputs"].shape[1]) for b in got}
    assert shapes <= set(allowed)
    assert len({(b["enc_tokens"].shape[1], b["dec_inputs"].shape[1]) for b in free}) > len(shapes)
    for bad in [((40, 8),), ((32, 16),), ((32,),)]:
        cfg.data.batch_shapes = bad
        with pytest.raises(ValueError, match="data.batch_shapes: .* not an .encoder, decoder. pair"):
            ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)


@pytest.mark.parametrize("workers", [0, 1])
def test_length_buckets_resume_mid_window_exactly(tokenizer, tmp_path, workers):
    cfg = _bucketed(tmp_path, workers=workers)
    it = ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)
    first = _take(it, 4)  # one batch into the second window
    state = json.loads(json.dumps(it.get_state()))
    if not workers:  # (with workers, grain's state holds each worker's)
        assert state["pipeline"]["emitted"] == 1 and state["pipeline"]["window"] == 1
    want = _take(it, 5)  # the rest of window 1 and all of window 2
    it.close()
    again = ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)
    again.set_state(state)
    got = _take(again, 5)
    for x, y in zip(got, want, strict=True):
        _equal(x, y)
    assert again.counters == it.counters
    again.close()
    if workers:  # a worker bucket exactly as the main process does
        cfg.data.num_workers = 0
        local = _take(ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1), 9)
        for x, y in zip(first + want, local, strict=True):
            _equal(x, y)


def test_length_buckets_off_by_default_and_config_errors(tokenizer, tmp_path):
    cfg = _bucketed(tmp_path)
    assert ip.length_buckets(cfg) == (3, (*ENC_SIZES, L), (*DEC_SIZES, T))
    assert ip.length_buckets(_config(tmp_path, {"a": 1.0})) is None  # configs/common.py: off
    cfg.data.dec_length_buckets = ()
    assert ip.length_buckets(cfg)[2] == (T,)  # an empty side stays at its maximum
    with pytest.raises(ValueError, match="needs process_count == 1"):
        ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=2)
    cfg.data.length_buckets = (16, 2 * L)
    with pytest.raises(ValueError, match=r"data.length_buckets \[320\] not in \[1, 160\]"):
        ip.make_train_iterator(cfg, tokenizer, process_index=0, process_count=1)


# -- evaluation ----------------------------------------------------------------------------------
def test_eval_batches_are_deterministic_and_padded(tokenizer, tmp_path):
    recs = [_record(i, turns=TURNS[: i % 4]) for i in range(5)]  # record 0 and 4 have no turns
    rec_lib.write_records(tmp_path / "val.arrayrecord", recs)
    cfg = _config(tmp_path, {}, batch=4)
    batches = ip.make_eval_batches(cfg, tokenizer, "val", tasks=("guesser", "questioner"))
    assert len(batches) == 2  # 5 guesser + 3 questioner examples
    valid = np.concatenate([b["valid"] for b in batches])
    assert valid.tolist() == [True] * 8
    tasks = np.concatenate([b["task_id"] for b in batches])
    assert tasks.tolist() == [1, 1, 0, 1, 0, 1, 0, 1]  # file order, tasks in the order asked
    np.testing.assert_array_equal(np.concatenate([b["record_index"] for b in batches]), [0, 1, 1, 2, 2, 3, 3, 4])
    for x, y in zip(batches, ip.make_eval_batches(cfg, tokenizer, "val", tasks=("guesser", "questioner")), strict=True):
        _equal(x, y)
    (small,) = ip.make_eval_batches(cfg, tokenizer, "val", max_examples=3)
    assert small["valid"].tolist() == [True, True, True, False] and small["image"].shape == (4, S, S, 3)
    halves = [ip.make_eval_batches(cfg, tokenizer, "val", process_index=p, process_count=2)[1] for p in range(2)]
    np.testing.assert_array_equal(np.concatenate([h["valid"] for h in halves]), [True, False, False, False])


def test_region_targets_put_each_object_in_the_cell_of_its_centre(tokenizer):
    rec = _record(boxes=[[1, 1, 5, 5], [13, 9, 23, 15], [2, 2, 4, 4]], labels=["cup", "bowl", "ball"], target=0)
    t = ip.region_targets(rec, tokenizer, 2)  # 24x16 image, 2x2 grid: cells 12x8 px
    assert t["region_words"].shape == (4, ip.REGION_WORDS) and t["region_bins"].shape == (4, 4)
    # cup (centre 3,3) and ball (3,3 too) share cell 0: the one nearer the cell centre (6,4) is the
    # cup (the same distance, first wins); bowl (18,12) is in cell 3; cells 1 and 2 are empty
    np.testing.assert_array_equal(t["region_bins"][0], tk.box_to_bins([1, 1, 5, 5], 24, 16))
    np.testing.assert_array_equal(t["region_bins"][3], tk.box_to_bins([13, 9, 23, 15], 24, 16))
    assert (t["region_bins"][1:3] == -1).all() and (t["region_words"][1:3] == 0).all()
    assert int(t["target_cell"]) == 0  # target 0, the cup
    words = lambda cell: [int(i) for i in t["region_words"][cell] if i]  # noqa: E731
    assert words(0) == tokenizer.encode("cup")[: ip.REGION_WORDS]
    assert words(3) == tokenizer.encode("bowl")[: ip.REGION_WORDS]
    # scene metadata with attributes (the tabletop world) gives 'colour category'
    meta = {"scene": {"objects": [{"colour": "red", "category": "cup"}, {"colour": "blue", "category": "bowl"}]}}
    assert ip.object_descriptions(_record(meta=meta)) == ["red cup", "blue bowl"]
    assert ip.object_descriptions(_record()) == ["cup", "bowl"]


def test_candidate_cells_follow_the_dialogue_prefix(tokenizer):
    # three objects, one per cell of the 2x2 grid but cell 2; the request fits objects 0 and 2, the
    # first answer rules out 0, the second turn leaves 2
    boxes = [[1, 1, 5, 5], [13, 9, 23, 15], [14, 1, 22, 6]]
    two = TURNS[:2]
    meta = {"candidates0": [0, 2], "dialogue": [{"after": [0, 2]}, {"after": [2]}]}
    rec = _record(boxes=boxes, labels=["cup", "bowl", "cup"], target=2, turns=two, meta=meta)
    owner = ip.cell_objects(rec, 2)
    assert owner.tolist() == [0, 2, -1, 1]
    assert ip.dialogue_candidates(rec, 0) == [0, 2] and ip.dialogue_candidates(rec, 2) == [2]
    assert ip.candidate_cells(rec, owner, 0).tolist() == [1, 1, -1, 0]
    assert ip.candidate_cells(rec, owner, 2).tolist() == [0, 1, -1, 0]
    # no candidates in the meta, or a dialogue that is not the record's: unknown (-1) everywhere
    assert ip.candidate_cells(_record(boxes=boxes, labels=["a", "b", "c"], target=0), owner, 0).tolist() == [-1] * 4
    stale = _record(boxes=boxes, labels=["a", "b", "c"], target=2, turns=TURNS, meta=meta)
    assert ip.dialogue_candidates(stale, 1) is None
    with pytest.raises(rec_lib.InvalidRecordError, match="candidates"):
        ip.dialogue_candidates(_record(boxes=boxes, labels=["a", "b", "c"], target=2, turns=two,
                                       meta={**meta, "candidates0": [0, 7]}), 0)
    # per task: the Guesser gets the full dialogue's set, the Questioner its prefix's, captions none
    c = _config(".", {"a": 1.0}, tasks={"guesser": 1.0, "questioner": 1.0, "caption": 1.0})
    c.model.resnet_stages = 3  # grid = 32 / 16 = 2
    c.model.region_heads = True
    exs = ip.expand_record(rec, tokenizer, c, np.random.default_rng(0))
    by_task = {ip.TASKS[int(e["task_id"])]: (int(e["turn"]), e["region_cands"].tolist()) for e in exs}
    assert by_task[Task.GUESSER] == (2, [0, 1, -1, 0]) and by_task[Task.CAPTION][1] == [-1] * 4
    k, cands = by_task[Task.QUESTIONER]
    assert cands == ip.candidate_cells(rec, owner, k).tolist()


def test_region_targets_are_added_only_with_region_heads(tokenizer):
    c = _config(".", {"a": 1.0}, tasks={"guesser": 1.0, "caption": 1.0})
    c.model.resnet_stages = 2  # grid = 32 / 8 = 4
    assert "region_words" not in ip.expand_record(_record(), tokenizer, c, np.random.default_rng(0))[0]
    c.model.region_heads = True
    exs = ip.expand_record(_record(), tokenizer, c, np.random.default_rng(0))
    assert len(exs) == 2 and all(e["region_bins"].shape == (16, 4) for e in exs)
    assert (exs[0]["region_bins"][:, 0] >= 0).sum() == 2
    # the Guesser's prompt singles out the target (bowl, centre (17, 9) of 24x16: cell row 2, col 2);
    # a caption does not
    by_task = {ip.TASKS[int(e["task_id"])]: int(e["target_cell"]) for e in exs}
    assert by_task == {Task.GUESSER: 2 * 4 + 2, Task.CAPTION: -1}


def test_relation_targets_rank_each_label_and_name_what_each_object_is_nearest_to(tokenizer):
    # a 48x16 image on a 4x4 grid (cells 12x4 px): cups centred at (4, 2), (20, 10), (40, 2) and a
    # bowl at (26, 14), each in its own cell
    boxes = [[2, 1, 6, 3], [18, 9, 22, 11], [38, 1, 42, 3], [24, 13, 28, 15]]
    rec = _record(image=_png(48, 16), width=48, height=16, boxes=boxes, labels=["cup", "cup", "cup", "bowl"],
                  target=1)
    owner = ip.cell_objects(rec, 4)
    cells = [int(np.flatnonzero(owner == i)[0]) for i in range(4)]
    t = ip.relation_targets(rec, tokenizer, owner)
    assert t["region_rank"].shape == (16, 2) and t["region_near"].shape == (16, ip.REGION_WORDS)
    assert [t["region_rank"][c].tolist() for c in cells] == [[0, 2], [1, 1], [2, 0], [0, 0]]
    empty = np.setdiff1d(np.arange(16), cells)
    assert (t["region_rank"][empty] == -1).all() and (t["region_near"][empty] == 0).all()
    near = lambda i: sorted(int(x) for x in t["region_near"][cells[i]] if x)  # noqa: E731
    cup, bowl = tokenizer.encode("cup"), tokenizer.encode("bowl")
    # the middle cup is the nearest cup to the bowl (7.2 px against 18.4 and 25.1) and to the right
    # cup (21.5 against 36); the left cup is the nearest cup to the middle one (17.9 against 21.5);
    # the right cup is nearest to nothing; the only bowl is the nearest bowl to every cup
    assert near(1) == sorted(set(bowl + cup)) and near(0) == sorted(cup) and near(2) == []
    assert near(3) == sorted(cup)
    # the fourth and later of a label share the last rank (centres x 4, 16, 28, 40, 44, one cell each)
    xy = [(4, 2), (16, 6), (28, 10), (40, 14), (44, 2)]
    many = _record(image=_png(48, 16), width=48, height=16, boxes=[[x - 2, y - 1, x + 2, y + 1] for x, y in xy],
                   labels=["cup"] * 5, target=0)
    ranks = ip.relation_targets(many, tokenizer, ip.cell_objects(many, 4))["region_rank"]
    assert sorted(map(tuple, ranks[ranks[:, 0] >= 0].tolist())) == [(0, 3), (1, 3), (2, 2), (3, 0), (3, 1)]
    # no labels: nothing to rank or name
    bare = _record(labels=[])
    tb = ip.relation_targets(bare, tokenizer, ip.cell_objects(bare, 2))
    assert (tb["region_rank"] == -1).all() and (tb["region_near"] == 0).all()
    # in examples only with model.relation_head (and the region heads)
    c = _config(".", {"a": 1.0}, tasks={"guesser": 1.0})
    c.model.resnet_stages = 2  # 32 px: a 4x4 grid
    c.model.region_heads = True
    assert "region_rank" not in ip.sample_example(rec, tokenizer, c, np.random.default_rng(0))
    c.model.relation_head = True
    ex = ip.sample_example(rec, tokenizer, c, np.random.default_rng(0))
    np.testing.assert_array_equal(ex["region_rank"], t["region_rank"])
    np.testing.assert_array_equal(ex["region_near"], t["region_near"])
