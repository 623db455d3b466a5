"""Evaluation: end to end on a tiny tabletop world with two tiny checkpoints (JSON + markdown with every
section), MT-VG equal to a direct computation, cross-validation wiring (each role's calls use its own
checkpoint's weights), the HRI bench per subset x style, reproducible random baselines, R@k plumbing
with a perfect scorer, and the shared-encoder candidate scores equal to RoleModel.sequence_logprob."""

import dataclasses
import json
import os

import jax
import numpy as np
import pytest

from configs import common
from data_pipelines.tabletop import evaluators as tabletop_eval
from sinvig_jax import evaluate as ev
from sinvig_jax import metrics, prompts
from sinvig_jax.evaluators import common as ecommon
from sinvig_jax.evaluators import dialogue_text, grounding
from sinvig_jax.inference import RoleModel, box_tokens_to_pixels
from sinvig_jax.models import build_model, get_model_config
from sinvig_jax.prompts import Task

N_TEST = 6  # records evaluated per run (of the small world's 12)
# METEOR (tested in test_metrics.py) is left out here: its JVM start costs ~10 s per call on 2 cores.
TEST_TEXT_METRICS = "BLEU-1,BLEU-4,ROUGE-L,CIDEr,SPICE"


def _tiny_config(tok_path: str, data_dir: str):
    c = common.base_config()
    m = get_model_config("tabletop_tiny")
    m.update(d_model=32, num_heads=2, enc_layers=1, dec_layers=1, ffn_dim=64, resnet_width=8, resnet_stages=2,
             image_size=16, max_enc_text_len=64, max_dec_len=12, vocab_size=1104, dropout=0.0, drop_path=0.0)
    c.model = m
    c.tokenizer.path = tok_path
    c.data.dir = data_dir
    c.decode.max_turns = 2
    c.decode.max_question_len = 6
    return c


def _random_params(shapes, seed: int):
    """Random weights of the right shapes without compiling the model's init (slow on 2 shared cores):
    norm scales 1, everything else N(0, 0.05^2)."""
    rng = np.random.default_rng(seed)

    def leaf(path, s):
        if jax.tree_util.keystr(path).endswith("['scale']"):
            return np.ones(s.shape, s.dtype)
        return (0.05 * rng.standard_normal(s.shape)).astype(s.dtype)

    return jax.tree_util.tree_map_with_path(leaf, shapes)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A small tabletop world, its tokenizer and two tiny checkpoints with different weights."""
    from data_pipelines.tabletop import WorldConfig, write_dataset
    from sinvig_jax.checkpoint import Checkpointer
    from sinvig_jax.models.encdec import init_variables
    from sinvig_jax.tokenizer import Tokenizer

    root = tmp_path_factory.mktemp("evalworld")
    data = root / "data"
    write_dataset(data, WorldConfig.small(), splits=("train", "test", "hri"), progress=False)
    tok = Tokenizer.train((data / "corpus.txt").read_text().splitlines(), data / "tokenizer.model", vocab_size=1100)
    config = _tiny_config(str(data / "tokenizer.model"), str(data))
    model = build_model(config.model)
    shapes = jax.eval_shape(lambda r: init_variables(model, r), jax.random.key(0))["params"]
    ckpts = {}
    for name, seed in (("ckA", 0), ("ckB", 1)):
        params = _random_params(shapes, seed)
        ck = Checkpointer(str(root / name), keep=1)
        ck.save(1, {"params": params, "step": np.int32(1)}, {}, config)
        ck.close()
        ckpts[name] = str(root / name)
    return {"root": root, "data": str(data), "tok": tok, "ckpt": ckpts}


def _fingerprint(variables) -> float:
    return round(float(np.asarray(jax.tree.leaves(variables)[0], np.float64).sum()), 5)


@pytest.fixture(scope="module")
def fingerprints(world):
    return {n: _fingerprint(ecommon.load_role(d).variables) for n, d in world["ckpt"].items()}


def test_end_to_end_writes_json_and_markdown_with_all_sections(world, tmp_path):
    """One CLI run with every default evaluator of the test split; MT-VG equals a direct computation."""
    out = tmp_path / "results.json"
    argv = ["--checkpoint", world["ckpt"]["ckA"], "--data", world["data"], "--split", "test", "--max_examples",
            str(N_TEST), "--num_candidates", "5", "--batch_size", "8", "--score_batch_size", "20", "--out", str(out),
            "--no_progress", "--text_metrics", TEST_TEXT_METRICS]
    assert ev.main(argv) == 0
    res = json.loads(out.read_text())
    assert res["split"] == "test" and res["num_records"] == N_TEST
    assert set(res["sections"]) == {"mt_vqg", "mt_vqa", "mt_vg", "baselines", "ivg", "ivg_user"}
    assert not res["unavailable"]
    for name in ("mt_vqg", "mt_vqa"):
        s = res["sections"][name]
        assert set(s["text"]) == set(TEST_TEXT_METRICS.split(","))
        assert s["text"]["SPICE"] is None and "SPICE" in s["unavailable"]  # offline: reported, never a number
        for m in ("BLEU-1", "BLEU-4", "ROUGE-L", "CIDEr"):
            assert isinstance(s["text"][m], float)
        c = s["candidates"]
        assert c["count"] == 5 and c["requested"] == 5 and "sampling" in c and c["seed"] == 0
        r = s["retrieval"]
        assert 0 <= r["r1"] <= r["r5"] == 1.0 and 1 <= r["mean_rank"] <= 5  # R@5 of 5 candidates is 1
    for name in ("ivg", "ivg_user"):
        g = res["sections"][name]
        assert g["n"] == N_TEST and 0 <= g["mean_turns"] <= 2  # decode.max_turns = 2
        lines = [json.loads(x) for x in open(g["log"], encoding="utf-8")]
        assert len(lines) == N_TEST
        assert {"request", "dialogue", "final_box", "target_box", "iou", "success"} <= set(lines[0])
        assert all(len(e["dialogue"]) == e["num_turns"] for e in lines)
        sva = g["stop_vs_ambiguity"]  # tabletop records: the stopper split by the request's ambiguity
        assert sva["unambiguous"]["n"] + sva["ambiguous"]["n"] == N_TEST
        assert sum(e["initial_candidates"] > 1 for e in lines) == sva["ambiguous"]["n"]
    assert res["sections"]["mt_vg"]["by_clue"]["initial_candidates"]
    assert "## MT-VG by what the Guesser needed" in open(os.path.splitext(out)[0] + ".md", encoding="utf-8").read()
    assert {"no_dialogue", "random_box", "random_object", "random_candidate"} <= set(res["sections"]["baselines"])
    md = open(os.path.splitext(out)[0] + ".md", encoding="utf-8").read()
    assert res["command"].startswith("python -m sinvig_jax.evaluate --checkpoint") and res["command"] in md
    for header in ("| MT-VQG |", "MT-VQA", "MT-VG", "IVG", "**R@1**", "**MeanRank**", "scripted user"):
        assert header in md
    assert "| n/a |" in md  # SPICE, and the baselines' empty text columns
    rc = res["sections"]["baselines"]["random_candidate"]  # picks among the request's candidates only
    assert rc["wrong_object"]["n"] > 0 and rc["wrong_object"]["request_candidate"] == 1.0
    assert next(line for line in md.splitlines() if line.startswith("| random_candidate |")).split(" | ")[5] == "100.0"
    model_row = next(line for line in md.splitlines() if line.startswith("| ckA |"))
    assert model_row.count("n/a") == 4  # SPICE (unavailable offline) and METEOR (not asked), VQG and VQA
    _check_mt_vg_equals_a_direct_computation(world, res)


def _check_mt_vg_equals_a_direct_computation(world, res):
    data = ecommon.EvalData.load(world["data"], "test", N_TEST)
    role = ecommon.load_role(world["ckpt"]["ckA"])
    # One batch of 8 rows (the run's shapes, so the compiled call is reused), built by hand.
    enc = np.zeros((8, role.max_enc), np.int32)
    for i, r in enumerate(data.records):
        ids = prompts.encode_prompt(role.tokenizer, prompts.build_prompt(Task.GUESSER, request=r.request,
                                                                          turns=r.turns), role.max_enc)
        enc[i, :len(ids)] = ids
    enc[N_TEST:] = enc[0]
    images = np.concatenate([data.images(role.image_size), np.repeat(data.images(role.image_size)[:1], 8 - N_TEST, 0)])
    tokens, _ = role.model.generate(role.variables, images, enc, kind="box", beam_size=1)
    boxes = box_tokens_to_pixels(np.asarray(tokens)[:N_TEST], data.image_sizes())
    ious = [float(metrics.box_iou(b, r.target_box)) for b, r in zip(boxes, data.records, strict=True)]
    vg = res["sections"]["mt_vg"]
    assert vg["n"] == N_TEST
    assert vg["success_rate"] == pytest.approx(np.mean(np.asarray(ious) > 0.5))
    assert vg["mean_iou"] == pytest.approx(np.mean(ious), abs=1e-6)


_INSTRUCTION_ROLE = {prompts.INSTRUCTIONS[Task.QUESTIONER]: "questioner", prompts.INSTRUCTIONS[Task.STOP]: "questioner",
                     prompts.INSTRUCTIONS[Task.GUESSER]: "guesser", prompts.INSTRUCTIONS[Task.ORACLE_ANSWER]: "oracle"}


def test_crossval_runs_each_role_with_its_own_checkpoint(world, fingerprints, tmp_path, monkeypatch):
    calls = []  # (role by the prompt's instruction, fingerprint of the weights passed)
    tok = world["tok"]

    def spy(name):
        orig = RoleModel.__dict__[name]

        def wrapped(self, variables, images, enc_tokens, *a, **kw):
            text = tok.decode([int(t) for t in np.asarray(enc_tokens)[0]])
            role = next(r for instr, r in _INSTRUCTION_ROLE.items() if instr in text)
            calls.append((role, _fingerprint(variables)))
            return orig(self, variables, images, enc_tokens, *a, **kw)

        monkeypatch.setattr(RoleModel, name, wrapped)

    spy("generate")
    spy("stop_prob")
    a, b = world["ckpt"]["ckA"], world["ckpt"]["ckB"]
    data = ecommon.EvalData.load(world["data"], "test", 4)
    # Never stops early (threshold 2), so every role plays; the second run's Oracle also states the requests.
    settings = ev.Settings(progress=False, batch_size=8, stop_threshold=2.0)
    for spec, want, request in ((f"q={a},g={a},o={b}", ("ckA", "ckA", "ckB"), "dataset"),
                                (f"q={b},g={a},o={a}", ("ckB", "ckA", "ckA"), "oracle")):
        dirs, _ = ev.parse_crossval(spec, {r: a for r in ecommon.ROLE_NAMES})
        calls.clear()
        run_settings = dataclasses.replace(settings, ivg_request=request)
        res = ev.evaluate(ev.load_assignment(dirs[0]), data, run_settings, ["ivg"], out_stem=str(tmp_path / "cv"))
        expect = dict(zip(ecommon.ROLE_NAMES, (fingerprints[w] for w in want), strict=True))
        assert {r for r, _ in calls} == {"questioner", "guesser", "oracle"}
        assert all(fp == expect[r] for r, fp in calls), calls
        log = [json.loads(x) for x in open(res["sections"]["ivg"]["log"], encoding="utf-8")]
        assert {e["request_from"] for e in log} == {"given" if request == "dataset" else "oracle"}

    # The CLI: one Table-3 row per assignment, names in the role columns.
    out = tmp_path / "cv.json"
    argv = ["--checkpoint", a, "--split", "test", "--max_examples", "4", "--evals", "mt_vg", "--batch_size", "8",
            "--crossval", f"q={a},g={a},o={b};q={b},g={b},o={b}", "--out", str(out), "--no_progress"]
    assert ev.main(argv) == 0
    res = json.loads(out.read_text())
    entries = res["crossval"]["entries"]
    assert [(e["roles"]["questioner"]["name"], e["roles"]["oracle"]["name"]) for e in entries] == \
        [("ckA", "ckB"), ("ckB", "ckB")]
    assert all(e["ivg"]["n"] == 4 for e in entries)
    md = (tmp_path / "cv.md").read_text()
    assert "| Q=ckA G=ckA O=ckB | ckA | ckA | ckB |" in md and "| ckB | ckB | ckB | ckB |" in md


def test_hri_bench_per_subset_and_style_with_a_readable_log(world, tmp_path):
    out = tmp_path / "hri.json"
    argv = ["--checkpoint", world["ckpt"]["ckA"], "--split", "hri", "--evals", "hri,mt_vg", "--styles",
            "polite,formal", "--batch_size", "8", "--stop_threshold", "2", "--out", str(out), "--no_progress"]
    assert ev.main(argv) == 0
    hri = json.loads(out.read_text())["sections"]["hri"]
    assert hri["n"] == 12 * 2 and set(hri["per_subset"]) == {"scene", "human", "language"}
    assert all(v["n"] == 4 * 2 for v in hri["per_subset"].values())
    assert set(hri["per_style"]) == {"polite", "formal"} and all(v["n"] == 12 for v in hri["per_style"].values())
    log = [json.loads(x) for x in open(hri["log"], encoding="utf-8")]
    assert len(log) == 24 and {e["style"] for e in log} == {"polite", "formal"}
    assert {e["subset"] for e in log} == {"scene", "human", "language"}
    assert all(isinstance(e["success"], bool) and len(e["final_box"]) == 4 for e in log)
    # Never stopped early (threshold 2): every game asked max_turns = 2 questions, each answered by the user.
    assert all(e["num_turns"] == 2 and e["stopped_by"] == "cap" and len(e["dialogue"]) == 2 for e in log)
    assert all(0 <= e["not_understood"] <= 2 and isinstance(e["user_resolved"], bool) for e in log)
    md = (tmp_path / "hri.md").read_text()
    assert "## HRI bench" in md and "formal (held out)" in md and "**scene**" in md


def test_random_baseline_is_reproducible_and_object_sized(world):
    data = ecommon.EvalData.load(world["data"], "test")
    a, b = grounding.random_boxes(data, seed=3), grounding.random_boxes(data, seed=3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, grounding.random_boxes(data, seed=4))
    first = ecommon.EvalData(data.records[:5], split="test")
    np.testing.assert_array_equal(grounding.random_boxes(first, seed=3), a[:5])  # per-record streams
    for r, box in zip(data.records, a, strict=True):
        assert box[0] >= 0 and box[1] >= 0 and box[2] <= r.width + 1e-3 and box[3] <= r.height + 1e-3
        sizes = np.asarray(r.boxes)[:, 2:] - np.asarray(r.boxes)[:, :2]
        assert np.isclose(sizes, box[2:] - box[:2], atol=1e-3).all(1).any()  # the size of one of its objects
    base = grounding.baselines(None, data, beam_size=1, batch_size=8, seed=3)
    assert base["random_box"]["success_rate"] == grounding.baselines(None, data, beam_size=1, batch_size=8,
                                                                     seed=3)["random_box"]["success_rate"]


def test_recall_with_a_perfect_scorer_is_one(world):
    data = ecommon.EvalData.load(world["data"], "test", N_TEST)
    role = ecommon.load_role(world["ckpt"]["ckA"])
    perfect = lambda q, cands, true_index: np.eye(len(cands[0]))[true_index]  # noqa: E731
    worst = lambda q, cands, true_index: -np.eye(len(cands[0]))[true_index]  # noqa: E731
    kw = dict(beam_size=1, batch_size=8, score_batch_size=20, num_candidates=5, seed=0, text_metric_names=("BLEU-1",))
    r = dialogue_text.evaluate_next_utterance(Task.QUESTIONER, role, data, scorer=perfect, **kw)["retrieval"]
    assert r == {"r1": 1.0, "r5": 1.0, "mean_rank": 1.0, "mrr": 1.0}
    r = dialogue_text.evaluate_next_utterance(Task.ORACLE_ANSWER, role, data, scorer=worst, **kw)["retrieval"]
    assert r["r1"] == 0.0 and r["mean_rank"] == 5.0


def test_shared_encoder_scores_equal_sequence_logprob(world):
    data = ecommon.EvalData.load(world["data"], "test", 4)
    role = ecommon.load_role(world["ckpt"]["ckA"])
    words = ["is it red?", "the left one?", "yes.", "no.", "is it big?", "which one?", "the cup.", "nope."]
    cands = [[words[(q + j) % len(words)] for j in range(5)] for q in range(4)]  # 4 queries x 5 (the run's shape)
    enc = [role.encode(Task.QUESTIONER, request=r.request, turns=()) for r in data.records]
    images = data.images(role.image_size)
    got = dialogue_text.score_candidates(role, Task.QUESTIONER, images, enc, np.arange(4), cands, batch_size=20)
    dec = [role.decoder_pair(Task.QUESTIONER, c) for cs in cands for c in cs]
    enc_rows = np.repeat(np.stack([ecommon.pad_to(e, role.max_enc) for e in enc]), 5, 0)
    want = role.model.sequence_logprob(role.variables, np.repeat(images[:4], 5, 0), enc_rows,
                                       np.stack([d[0] for d in dec]), np.stack([d[1] for d in dec]))
    np.testing.assert_allclose(got, np.asarray(want).reshape(4, 5), rtol=1e-5, atol=1e-5)


def test_crossval_specs_and_config_file(tmp_path):
    default = {"questioner": "D", "guesser": "D", "oracle": "D"}
    assert ev.parse_assignment("o=X", default) == {"questioner": "D", "guesser": "D", "oracle": "X"}
    with pytest.raises(ValueError, match="bad role assignment"):
        ev.parse_assignment("x=1", default)
    dirs, names = ev.parse_crossval("configs/crossval_example.py", default)
    assert len(dirs) == 4 and dirs[1] == {"questioner": "workdirs/tabletop_r0", "guesser": "workdirs/tabletop_r0",
                                          "oracle": "workdirs/tabletop_r2"}
    assert names["workdirs/tabletop_r2"] == "R2"


def test_summarize_boxes_splits_finding_objects_from_choosing_the_target(world):
    data = ecommon.EvalData.load(world["data"], "test")
    recs = [r for r in data.records if len(r.boxes) >= 2][:3]
    data = ecommon.EvalData(recs, split="test")
    other = [int(np.argmax(np.arange(len(r.boxes)) != r.target)) for r in recs]
    pred = np.stack([recs[0].boxes[recs[0].target], recs[1].boxes[other[1]], [0.0, 0.0, 0.5, 0.5]]).astype(np.float32)
    s = grounding.summarize_boxes(pred, data)
    assert s["success_rate"] == pytest.approx(1 / 3)
    assert s["object_hit_rate"] == pytest.approx(2 / 3)  # the third box is on nothing
    assert s["target_given_object"] == pytest.approx(1 / 2)  # one of the two on an object is the target
    assert s["chance_given_object"] == pytest.approx(np.mean([1 / len(r.boxes) for r in recs]))
    assert grounding.hit_objects(pred, data).tolist() == [recs[0].target, other[1], -1]
    # the one wrong object: is the request's candidate and of the target's category, or not
    m1 = recs[1].meta
    wo = s["wrong_object"]
    assert {k: wo[k] for k in ("n", "request_candidate", "same_category")} == {
        "n": 1, "request_candidate": float(other[1] in m1["candidates0"]),
        "same_category": float(recs[1].labels[other[1]] == recs[1].labels[recs[1].target])}
    # every wrong pick of a Guesser that picks among the request's candidates is one of them
    data = ecommon.EvalData.load(world["data"], "test")
    pick = [next((c for c in r.meta["candidates0"] if c != r.target), r.target) for r in data.records]
    boxes = np.stack([r.boxes[c] for r, c in zip(data.records, pick, strict=True)])
    wo = grounding.wrong_objects(grounding.hit_objects(boxes, data), data)
    assert wo["n"] == sum(c != r.target for r, c in zip(data.records, pick, strict=True)) > 0
    assert wo["request_candidate"] == 1.0
    for key in ("picks", "candidates"):  # each such pick / candidate is ruled out by one kind of turn
        assert sum(v[key] for v in wo["excluded_by"].values()) == pytest.approx(1.0)
    m = {"dialogue": [{"question": {"kind": "yn"}, "answer": {"polarity": "no"}, "after": [1, 2, 3]},
                      {"question": {"kind": "open"}, "answer": {"polarity": None}, "after": [1, 2]},
                      {"question": {"kind": "yn"}, "answer": {"polarity": "yes"}, "after": [1]}]}
    assert [tabletop_eval.excluding_turn(m, o) for o in (4, 3, 2, 1)] == ["no", "open", "yes", "none"]
    assert tabletop_eval.excluding_turn({"dialogue": [{"topic": "colour"}]}, 2) == "unknown"
    assert tabletop_eval.excluding_turn({"candidates0": [1, 2]}, 2) == "none"  # meta without turns
    plain = ecommon.EvalData([dataclasses.replace(recs[0], meta={})], split="test")
    assert grounding.wrong_objects(grounding.hit_objects(pred[:1], plain), plain) is None


def test_clue_breakdown_groups_by_candidates_mode_deciding_turn_and_held_out_parts(world):
    data = ecommon.EvalData.load(world["data"], "test")
    metas = [r.meta for r in data.records]
    hit = np.asarray([i % 2 == 0 for i in range(len(data))])
    on_object = hit | np.asarray([i % 3 == 0 for i in range(len(data))])
    b = grounding.clue_breakdown(hit, on_object, data)
    assert set(b) == {"initial_candidates", "request_mode", "deciding_clue", "held_out"}
    for split, groups in b.items():
        assert sum(g["n"] for g in groups.values()) == len(data), split
    # 'request' is exactly the records whose request fits one object, and its rate is theirs.
    single = np.asarray([len(m["candidates0"]) == 1 for m in metas])
    assert b["deciding_clue"]["request"]["n"] == single.sum() == b["initial_candidates"]["1"]["n"]
    assert b["deciding_clue"]["request"]["success_rate"] == pytest.approx(hit[single].mean())
    on = single & on_object
    assert b["deciding_clue"]["request"]["target_given_object"] == pytest.approx(hit[on].mean())
    # a turn that leaves one candidate names the clue
    m = {"candidates0": [1, 2, 3], "dialogue": [{"topic": "colour", "n_after": 2}, {"topic": "order", "n_after": 1}]}
    assert tabletop_eval.deciding_clue(m) == "order"
    assert tabletop_eval.deciding_clue({**m, "dialogue": m["dialogue"][:1]}) == "unresolved"
    # held-out parts: the formal style and a held-out (colour, category) target, alone or together
    formal = np.asarray([bool(m["heldout_style"]) for m in metas])
    assert sum(g["n"] for k, g in b["held_out"].items() if "style" in k) == formal.sum()
    assert [tabletop_eval.held_out({"heldout_style": s, "heldout_combo": c}) for s, c in
            ((False, False), (True, False), (False, True), (True, True))] == ["none", "style", "combo", "style+combo"]
    # records without tabletop metadata get no breakdown
    plain = ecommon.EvalData([dataclasses.replace(data.records[0], meta={})], split="test")
    assert grounding.clue_breakdown(hit[:1], on_object[:1], plain) is None


def test_stop_vs_ambiguity_on_crafted_games():
    from sinvig_jax.evaluators.games import stop_vs_ambiguity

    def game(cands, probs, turns, ok):
        return {"initial_candidates": cands, "stop_probs": probs, "num_turns": turns, "success": ok}

    entries = [game(1, [0.9], 0, True), game(1, [0.3, 0.8], 1, False), game(3, [0.2, 0.6], 1, True),
               game(2, [0.7], 0, False), {"stop_probs": [0.5], "num_turns": 0, "success": False}]  # no metadata
    s = stop_vs_ambiguity(entries)
    assert s["unambiguous"] == {"n": 2, "first_p_yes": pytest.approx(0.6), "asked": 0.5, "success_rate": 0.5}
    assert s["ambiguous"] == {"n": 2, "first_p_yes": pytest.approx(0.45), "asked": 0.5, "success_rate": 0.5}
    assert stop_vs_ambiguity([entries[-1]]) is None
