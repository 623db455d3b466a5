"""The tabletop world: ambiguity, informative dialogues, the simulated user, determinism, records."""

import json

import numpy as np
import pytest

from data_pipelines.tabletop import (
    DONT_UNDERSTAND,
    HELDOUT_COMBOS,
    HELDOUT_STYLE,
    SPLITS,
    TRAIN_STYLES,
    SimulatedUser,
    WorldConfig,
    generate_example,
    generate_split,
    parse_question,
    scene_from_meta,
)
from data_pipelines.tabletop.generate import stale_splits
from data_pipelines.tabletop.semantics import SIMPLE_ATTRS, Question, match, update

CFG = WorldConfig.small(n_train=150)


@pytest.fixture(scope="module")
def train():
    return list(generate_split(CFG, "train"))


@pytest.fixture(scope="module")
def heldout_splits():
    return [ex for s in ("val", "test", "hri") for ex in generate_split(CFG, s)]


def _labeled(train, heldout_splits):
    return train + heldout_splits


def test_requests_are_mostly_ambiguous(train):
    rate = np.mean([len(ex.candidates0) >= 2 for ex in train])
    assert rate >= 0.7, rate
    assert all(ex.candidates0 == match(ex.scene, ex.request_desc) for ex in train)


def test_refer_split_is_unambiguous_training_language():
    exs = list(generate_split(CFG.replace(n_refer=40), "refer"))
    assert len(exs) == 40
    for ex in exs:
        assert ex.candidates0 == [ex.target] and not ex.turns, ex.index  # the request alone picks it
        assert ex.style in TRAIN_STYLES and not ex.heldout_combo
        assert ex.labeled
    # its own seed stream: not a copy of train
    assert exs[0].to_record().to_bytes() != generate_example(CFG, "train", 0).to_record().to_bytes()


def test_refer_split_with_relational_and_pointing_requests():
    cfg = CFG.replace(n_refer=60, p_refer_selector=0.4, p_refer_gesture=0.2)
    exs = list(generate_split(cfg, "refer"))
    modes = {m: sum(ex.mode == m for ex in exs) for m in ("attr", "selector", "gesture")}
    assert sum(modes.values()) == 60 and min(modes.values()) >= 5, modes
    for ex in exs:  # still unambiguous: the ordinal / relational request or the gesture alone picks it
        assert ex.candidates0 == [ex.target] and not ex.turns, (ex.index, ex.mode)
        assert (ex.scene.gesture is not None) == (ex.mode == "gesture")
    assert any(ex.request_desc.order or ex.request_desc.near is not None or ex.request_desc.side
               or ex.request_desc.between for ex in exs if ex.mode == "selector")
    assert {ex.mode for ex in generate_split(CFG.replace(n_refer=20, p_refer_selector=0), "refer")} == {"attr"}
    assert "selector" in {ex.mode for ex in generate_split(CFG.replace(n_refer=20), "refer")}  # the default's 20%
    with pytest.raises(ValueError, match="p_refer_selector"):
        CFG.replace(p_refer_selector=0.7, p_refer_gesture=0.4)


def test_questions_are_informative_and_dialogue_ends_at_target(train, heldout_splits):
    for ex in _labeled(train, heldout_splits):
        cands = ex.candidates0
        assert ex.target in cands
        topics = [t.question.topic for t in ex.turns]
        assert len(topics) == len(set(topics)), (ex.index, topics)  # no attribute asked twice
        for t in ex.turns:
            q = t.question
            assert t.before == cands
            if q.kind == "yn":  # both answers would leave fewer candidates
                picked = match(ex.scene, q.desc, cands)
                assert 0 < len(picked) < len(cands)
            elif q.attr in SIMPLE_ATTRS:  # never asks what is already known
                assert len({ex.scene.attr(i, q.attr) for i in cands}) >= 2
            new = update(ex.scene, cands, q, t.answer)
            assert new == t.after and ex.target in new and len(new) < len(cands)
            cands = new
        assert cands == [ex.target], (ex.split, ex.index)
        # the record's meta carries the sets (the region heads' candidate targets)
        meta = ex.meta()
        assert meta["candidates0"] == ex.candidates0
        assert [d["after"] for d in meta["dialogue"]] == [t.after for t in ex.turns]
        assert all(d["n_after"] == len(d["after"]) for d in meta["dialogue"])


def test_boxes_inside_image_and_large_enough(train, heldout_splits):
    for ex in [*_labeled(train, heldout_splits), *generate_split(CFG, "unlabeled")]:
        W, H = ex.scene.width, ex.scene.height
        b = ex.scene.boxes()
        assert b.shape == (len(ex.scene.objects), 4) and 3 <= len(b) <= 8
        assert np.all(b[:, :2] >= 0) and np.all(b[:, 2] <= W) and np.all(b[:, 3] <= H)
        assert np.all(b[:, 2] > b[:, 0]) and np.all(b[:, 3] > b[:, 1])
        assert np.all(np.maximum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]) >= 12)
        for o in ex.scene.objects:  # visible extent lies within the whole shape
            assert o.box[0] >= o.full_box[0] - 1 and o.box[2] <= o.full_box[2] + 1  # +-1 px of outline
        assert ex.scene.image.shape == (H, W, 3) and ex.scene.image.dtype == np.uint8


def test_deterministic_and_independent_per_example():
    a = generate_example(CFG, "train", 7).to_record().to_bytes()
    b = generate_example(CFG, "train", 7).to_record().to_bytes()
    assert a == b
    assert [e.to_record().to_bytes() for e in generate_split(CFG, "train", 6, 8)][1] == a
    assert generate_example(CFG.replace(seed=1), "train", 7).to_record().to_bytes() != a
    assert generate_example(CFG, "val", 7).to_record().to_bytes() != a


def test_heldout_style_and_combos_absent_from_train(train, heldout_splits):
    assert all(ex.style != HELDOUT_STYLE for ex in train)
    assert all((o.colour, o.category) not in HELDOUT_COMBOS for ex in train for o in ex.scene.objects)
    assert any(ex.style == HELDOUT_STYLE for ex in heldout_splits)
    assert any(ex.heldout_combo for ex in heldout_splits)


def test_hri_subsets():
    hri = list(generate_split(CFG, "hri"))
    subsets = [ex.hri_subset for ex in hri]
    assert subsets == ["scene"] * 4 + ["human"] * 4 + ["language"] * 4
    for ex in hri:
        if ex.hri_subset == "human":
            assert ex.scene.gesture is not None and ex.target in ex.scene.pointed()
        if ex.hri_subset == "language":
            d = ex.request_desc
            assert d.afford or d.order or d.near is not None or d.between or d.side
        if ex.hri_subset == "scene":
            assert ex.scene.n_clutter >= 8 and len(ex.scene.objects) >= 6


def test_parser_reads_every_annotator_question(train, heldout_splits):
    for ex in _labeled(train, heldout_splits):
        for t in ex.turns:
            assert parse_question(t.q_text, ex.scene) == t.question, t.q_text


def test_simulated_user_agrees_with_annotator(train, heldout_splits):
    for ex in _labeled(train, heldout_splits):
        rec = ex.to_record()
        user = SimulatedUser.from_record(rec, rng=ex.index)
        assert user.request() == ex.request and user.candidates == ex.candidates0
        same = True
        for t in ex.turns:
            text = user.answer(t.q_text)
            a = user.last_answer
            assert a is not None and text != DONT_UNDERSTAND
            # ordinals and "closest to" depend on the candidates, which differ once one side corrected a 'no'
            if same or t.question.topic in SIMPLE_ATTRS:
                assert a.polarity == t.answer.polarity, (ex.split, ex.index, t.q_text)
                if a.polarity is None:
                    assert a.value == t.answer.value
            same = same and a == t.answer
            if same:
                assert user.candidates == t.after
            assert ex.target in user.candidates
        if same:
            assert user.resolved


def test_simulated_user_wording_variants_and_gibberish():
    ex = next(e for e in generate_split(CFG, "train") if len(e.candidates0) >= 2 and e.mode == "attr")
    s, tgt = ex.scene, ex.scene.objects[ex.target]
    user = SimulatedUser(s, ex.target, "terse", rng=0, request_desc=ex.request_desc)
    for q in ("blah blah?", "how are you?", "is it the shiny one?", "", "which one?", "what is the meaning of life"):
        assert user.answer(q) == DONT_UNDERSTAND
        assert user.last_answer is None
    assert user.candidates == ex.candidates0  # nothing it did not understand changed its state
    # slightly off wording still parses to the same meaning
    for text in ("What COLOR is it", "what's the colour?", "which colour"):
        assert parse_question(text, s) == Question("open", attr="colour"), text
    assert parse_question("is it the 2nd one from left", s).desc.order == (2, "left")
    assert parse_question("top or bottom", s).options == ("top", "bottom")
    q = parse_question(f"is it the {tgt.colour} one or the xyz one", s)
    assert q.kind == "yn" and q.desc.colour == tgt.colour
    user.answer(f"is it {tgt.colour}?")
    assert user.last_answer.polarity == "yes"
    wrong = next(c for c in ("red", "blue", "green") if c != tgt.colour)
    user.answer(f"do you mean the {wrong} {tgt.category}")
    assert user.last_answer.polarity == "no"
    user.answer("which colour is it?")
    assert user.last_answer.value == tgt.colour
    assert ex.target in user.candidates


def test_fresh_user_states_a_request_about_its_target():
    ex = generate_example(CFG, "unlabeled", 3)
    user = SimulatedUser(ex.scene, 1, "casual", rng=np.random.default_rng(5))
    assert user.request() and 1 in user.candidates
    with pytest.raises(ValueError):
        SimulatedUser(ex.scene, 1, "sarcastic")


def test_caption_lists_the_objects(train):
    for ex in train[:20]:
        n_words = len(ex.caption.split())
        assert ex.caption == ex.caption.lower() and n_words >= 2 * len({(o.colour, o.category)
                                                                        for o in ex.scene.objects})
        for o in ex.scene.objects:
            assert o.colour in ex.caption


def test_records_round_trip_and_cli(tmp_path):
    from data_pipelines.records import read_records
    from data_pipelines.tabletop.__main__ import main
    from data_pipelines.tabletop.grid import grid_image

    argv = ["--out", str(tmp_path), "--small", "--train", "20", "--val", "4", "--test", "4", "--unlabeled", "5",
            "--hri", "2", "--no-progress"]
    stats = main(argv)
    assert {p.name for p in tmp_path.iterdir()} >= {f"{s}.arrayrecord" for s in
                                                     ("train", "val", "test", "unlabeled", "hri")} | {"corpus.txt",
                                                                                                     "stats.json"}
    assert json.loads((tmp_path / "stats.json").read_text())["splits"]["train"]["count"] == 20
    assert stats["splits"]["hri"]["count"] == 6
    recs = list(read_records(tmp_path / "train.arrayrecord"))
    assert len(recs) == 20
    # the answer counts in the stats are those of the records' meta
    kinds = [("open" if t["question"]["kind"] != "yn" else t["answer"]["polarity"]) for r in recs
             for t in r.meta["dialogue"]]
    train_stats = stats["splits"]["train"]
    assert train_stats["answer_kinds"] == {k: kinds.count(k) for k in sorted(set(kinds))}
    assert train_stats["dialogues_with_no"] == sum(
        any(t["question"]["kind"] == "yn" and t["answer"]["polarity"] == "no" for t in r.meta["dialogue"])
        for r in recs)
    for i, r in enumerate(recs):
        r.validate(require_dialogue=True)
        assert r.to_bytes() == generate_example(WorldConfig.small(n_train=20), "train", i).to_record().to_bytes()
        scene = scene_from_meta(r.meta)
        np.testing.assert_allclose(scene.boxes(), r.boxes, atol=1e-3)
        assert [o.category for o in scene.objects] == r.labels and r.caption
    unl = list(read_records(tmp_path / "unlabeled.arrayrecord"))
    assert all(r.target == -1 and not r.request and not r.turns and not r.caption and len(r.boxes) for r in unl)
    corpus = (tmp_path / "corpus.txt").read_text().splitlines()
    assert corpus and all(line == line.lower() and line.strip() for line in corpus)
    assert recs[0].request.lower() in corpus
    assert not any(w in " ".join(corpus).split() for w in ("kindly", "affirmative"))  # held-out style words
    img = grid_image(recs[:4], cols=2)
    assert img.size[0] > 2 * 96 * 3


def test_cli_update_writes_only_stale_splits(tmp_path, capsys):
    from data_pipelines.tabletop.__main__ import main

    base = ["--out", str(tmp_path), "--small", "--train", "8", "--val", "2", "--test", "2", "--unlabeled", "2",
            "--hri", "1", "--refer", "6", "--no-progress"]
    main(base + ["--refer-selector", "0"])  # a world from before the refer knob's default

    def snapshot():
        return {p.name: p.read_bytes() for p in tmp_path.glob("*.arrayrecord")} | {
            "corpus.txt": (tmp_path / "corpus.txt").read_bytes()}

    def stats():
        return json.loads((tmp_path / "stats.json").read_text())

    before = snapshot()
    assert main(base + ["--refer-selector", "0", "--update"]) == {} and "up to date" in capsys.readouterr().out
    main(base + ["--update"])  # the default knob now: refer alone is stale
    assert "writing refer (" in capsys.readouterr().out
    after = snapshot()
    assert after["refer.arrayrecord"] != before["refer.arrayrecord"]
    assert {k: v for k, v in after.items() if k != "refer.arrayrecord"} == {
        k: v for k, v in before.items() if k != "refer.arrayrecord"}
    st = stats()
    assert st["config"]["p_refer_selector"] == 0.2 and st["splits"]["refer"]["count"] == 6
    assert set(st["split_words"]) == set(SPLITS) and st["vocabulary_size_all"] >= st["vocabulary_size_train"] > 0
    # byte for byte what a fresh world under the same config writes
    fresh = tmp_path / "fresh"
    main(["--out", str(fresh)] + base[2:] + ["--splits", "refer"])
    assert (fresh / "refer.arrayrecord").read_bytes() == after["refer.arrayrecord"]
    assert main(base + ["--update"]) == {}
    # another size: only that split (and, for train, the corpus) is rewritten
    main(base[:4] + ["12"] + base[5:] + ["--update"])
    assert "writing train (" in capsys.readouterr().out
    st = stats()
    assert st["config"]["n_train"] == 12 and st["splits"]["train"]["count"] == 12 and st["corpus_lines"] > 0
    assert snapshot()["val.arrayrecord"] == before["val.arrayrecord"]
    # twins (a knob of train alone, its last yes / no turn by default) are written with train: a missing
    # file makes train stale; none removes it; a stats.json from before the knob means none
    from data_pipelines.records import read_records

    grown = base[:4] + ["12"] + base[5:]
    twins_bytes = snapshot()["twins.arrayrecord"]  # written with train just now
    assert stats()["config"]["twin_turns"] == "last"
    assert stats()["splits"]["train"]["twins"]["count"] == len(list(read_records(tmp_path / "twins.arrayrecord")))
    (tmp_path / "twins.arrayrecord").unlink()
    main(grown + ["--update"])
    assert "writing train (" in capsys.readouterr().out and snapshot()["twins.arrayrecord"] == twins_bytes
    main(grown + ["--twin-turns", "none", "--update"])
    assert not (tmp_path / "twins.arrayrecord").exists() and stats()["config"]["twin_turns"] == ""
    old = stats()
    del old["config"]["twin_turns"]
    (tmp_path / "stats.json").write_text(json.dumps(old))
    assert main(grown + ["--twin-turns", "none", "--update"]) == {} and "up to date" in capsys.readouterr().out
    main(grown + ["--update"])  # the default again: train and its twins rewritten, the same bytes
    assert "writing train (" in capsys.readouterr().out and snapshot()["twins.arrayrecord"] == twins_bytes
    # writing one split without --update keeps the other splits' sizes in the stats
    main(["--out", str(tmp_path), "--small", "--splits", "val", "--val", "3", "--no-progress"])
    st = stats()
    assert st["config"]["n_val"] == 3 and st["config"]["n_train"] == 12 and st["splits"]["refer"]["count"] == 6
    # a knob that shapes a split not being written: a clear error, nothing written
    kept = snapshot()
    with pytest.raises(SystemExit):
        main(base + ["--splits", "hri", "--refer-selector", "0.5"])
    err = capsys.readouterr().err
    assert "p_refer_selector 0.2 -> 0.5" in err and "shapes refer (not being written)" in err and snapshot() == kept
    with pytest.raises(SystemExit):  # a field every split depends on
        main(base + ["--splits", "hri", "--image-size", "64"])
    assert "image_size 96 -> 64), which every split depends on" in capsys.readouterr().err and snapshot() == kept
    # a shared field: every split is stale
    assert set(stale_splits(tmp_path, WorldConfig.small(image_size=64))) == set(SPLITS)


def test_user_survives_random_questions():
    """Word salad from the world's own vocabulary never crashes the user or makes it lie."""
    words = ("is it the a red blue big small cup mug ball bowl left right top bottom of near next to between "
             "and or what which where colour kind size side from second first leftmost counting one ? ,").split()
    rng = np.random.default_rng(0)
    for k in range(6):
        ex = generate_example(CFG, "val", k)
        user = SimulatedUser.from_record(ex.to_record(), rng=k)
        for _ in range(60):
            text = " ".join(rng.choice(words, int(rng.integers(1, 9))))
            assert isinstance(user.answer(text), str)
            assert ex.target in user.candidates


def test_twins_answer_a_turn_the_other_way_and_follow_it(train, tmp_path):
    """A twin keeps the scene, request, earlier turns and question; its answer says something else
    (the other polarity, another value), its target is another object that answer fits, and replaying
    the world's semantics over its turns ends at that target (so the input pipeline's candidate
    targets stay right)."""
    from data_pipelines.records import read_records, write_records
    from data_pipelines.tabletop import twins
    from data_pipelines.tabletop.semantics import Answer, answer_kind

    recs = [ex.to_record() for ex in train]
    by_id = {r.image_id: r for r in recs}
    counts = {}
    made = list(twins.twins(iter(recs), which="all", counts=counts))
    assert counts["records"] == len(recs) and {"twin_yes", "twin_no", "twin_open"} <= set(counts)
    for t in made:
        r, k = by_id[t.meta["twin_of"]], t.meta["twin_turn"]
        assert t.image_id == f"{r.image_id}-twin{k}"
        assert t.image == r.image and t.request == r.request and np.array_equal(t.boxes, r.boxes)
        assert t.turns[:k] == r.turns[:k] and t.turns[k][0] == r.turns[k][0] and t.target != r.target
        old, new = r.meta["dialogue"][k], t.meta["dialogue"][k]
        assert old["question"] == new["question"]
        if answer_kind(old) == "open":
            assert answer_kind(new) == "open" and new["answer"]["value"] != old["answer"]["value"]
        else:
            assert {answer_kind(old), answer_kind(new)} == {"yes", "no"}
        scene, cands = scene_from_meta(t.meta), t.meta["candidates0"]
        topics = []
        for d in t.meta["dialogue"]:
            q, a = Question.from_json(d["question"]), Answer(**d["answer"])
            assert Question.from_json(q.to_json()) == q
            cands = update(scene, cands, q, a)
            assert cands == d["after"] and t.target in cands
            topics.append(d["topic"])
        assert cands == [t.target] and len(topics) == len(set(topics)) <= CFG.max_turns
        assert len(t.turns) == len(t.meta["dialogue"])
        t.validate(require_dialogue=True)
    # the default, one twin per record at its last yes / no turn, is those of "all" at that turn
    last = list(twins.twins(iter(recs)))
    with_yn = [r for r in recs if twins.twin_turns(r.meta, "last")]
    assert 0.5 * len(with_yn) < len(last) <= len(with_yn)
    assert all(t.meta["twin_turn"] == twins.twin_turns(by_id[t.meta["twin_of"]].meta, "last")[0] for t in last)
    assert [t.to_bytes() for t in twins.twins(iter(recs))] == [t.to_bytes() for t in last]  # deterministic
    assert twins.twin(next(r for r in recs if not r.turns), np.random.default_rng(0)) is None
    with pytest.raises(ValueError, match="twin turns"):
        twins.twin_turns(recs[0].meta, "first")

    write_records(tmp_path / "train.arrayrecord", recs)
    assert twins.main(["--data", str(tmp_path), "--no-progress"]) == 0
    out = list(read_records(tmp_path / "twins.arrayrecord"))
    assert [o.to_bytes() for o in out] == [t.to_bytes() for t in last]
    with pytest.raises(SystemExit, match="no such file"):
        twins.main(["--data", str(tmp_path / "missing"), "--no-progress"])


def test_contrast_pairs_differ_in_the_flipped_answer_alone(train):
    """analysis/contrast_pairs.py: each dialogue with a last-yes / no-turn twin, beside it in order; a
    "minimal" pair's prompts are word for word the same but for that turn's answer, which flips
    polarity, and their targets differ; a "continued" pair's twin goes on past it."""
    from analysis.contrast_pairs import contrast_pairs, pair_scores, table
    from data_pipelines.tabletop.semantics import answer_kind
    from sinvig_jax.evaluators.common import EvalData

    orig, twin, groups = contrast_pairs(EvalData([ex.to_record() for ex in train], split="train"))
    assert len(orig) == len(twin) == len(groups) > 10 and {"minimal: yes", "minimal: no"} <= set(groups)
    for r, t, g in zip(orig.records, twin.records, groups, strict=True):
        k = t.meta["twin_turn"]
        assert t.meta["twin_of"] == r.image_id and t.target != r.target
        assert g.endswith(answer_kind(r.meta["dialogue"][k]))
        assert {answer_kind(r.meta["dialogue"][k]), answer_kind(t.meta["dialogue"][k])} == {"yes", "no"}
        if g.startswith("minimal"):
            assert len(r.turns) == len(t.turns) == k + 1 and r.turns[:k] == t.turns[:k]
            assert r.turns[k][0] == t.turns[k][0] and r.turns[k][1] != t.turns[k][1] and r.request == t.request
        else:
            assert len(t.turns) > k + 1 or len(r.turns) > k + 1
    # a Guesser that boxes the original's target in both gets every original and no twin right
    boxes = orig.target_boxes()
    scores = pair_scores(orig, twin, boxes, boxes)
    assert scores["original"].all() and not scores["twin"].any() and scores["twin_on_orig"].all()
    rows = table(groups, scores)
    assert rows["all"]["n"] == len(groups) and rows["all"]["both"] == 0.0 and rows["minimal"]["same_box"] == 1.0
