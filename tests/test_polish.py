"""LLM polishing: parsing, the meaning filter, the batched chunk with a scripted LLM and a stand-in
Guesser, the resumable run, and training reading both variants of a polished game."""

import io
import json
import re

import ml_collections
import numpy as np
import pytest
from PIL import Image

from configs import common
from data_pipelines import records as rec_lib
from sinvig_jax import input_pipeline as ip
from sinvig_jax.polish import __main__ as polish_cli
from sinvig_jax.polish import dialogue as dl
from sinvig_jax.polish import prompts as pr
from sinvig_jax.polish.run import Settings, polish_chunk

TARGET, OTHER = [12.0, 4.0, 22.0, 14.0], [2.0, 2.0, 10.0, 8.0]


def _png(w=24, h=16):
    buf = io.BytesIO()
    Image.new("RGB", (w, h), (120, 60, 30)).save(buf, format="PNG")
    return buf.getvalue()


def _game(i, turns=(("is it the red one?", "no, the blue one."),), request="give me the bowl"):
    return rec_lib.Record(image=_png(), width=24, height=16, image_id=f"img{i}-t1", boxes=[OTHER, TARGET],
                          labels=["cup", "bowl"], target=1, request=request, turns=list(turns),
                          caption="a red cup and a blue bowl", source="selfplay_r1")


class ScriptedLLM:
    """Answers each of the four steps by its prompt; `mode` picks how the rewrites go wrong."""

    name = "scripted"

    def __init__(self, mode="good"):
        self.mode, self.calls, self.prompts = mode, 0, 0

    def complete(self, prompts, *, max_tokens=256, temperature=0.0, seed=0):
        self.calls += 1
        self.prompts += len(prompts)
        return [self._one(p[-1]["content"]) for p in prompts]

    def _one(self, user):
        if user.startswith("A person asked"):
            return "- the person wants the bowl\n- it is blue"
        if "everyday situations" in user:
            return "Here are some:\n1. cooking dinner\n2. setting the table\n3. cleaning up"
        dialogue = user.split("Dialogue:\n", 1)[1].split("\n\n", 1)[0].splitlines()
        if self.mode == "flip" and "Rewritten" in user:
            return "\n".join(ln.replace("no, the blue", "yes, the blue") for ln in dialogue)
        if self.mode == "copy":  # a verbatim repeat enriches nothing
            return "\n".join(dialogue)
        if self.mode == "short":
            return dialogue[0]
        if self.mode == "lost":  # parses and keeps the meaning, but the Guesser no longer finds the bowl
            return "\n".join(ln.replace("bowl", "thing") for ln in dialogue)
        tag = "while cooking, " if "Rewritten" in user else "so, "
        return "Sure!\n" + "\n".join(re.sub(r"^(human|agent): ", rf"\1: {tag}", ln) for ln in dialogue) + "\nDone."


class BowlGuesser:
    """The target's box when the request names the bowl, else the other object's."""

    name = "bowl-guesser"

    def __init__(self):
        self.rows = 0

    def ground_batch(self, images, requests, turns):
        self.rows += len(requests)
        return np.asarray([TARGET if "bowl" in r else OTHER for r in requests], np.float32)


# -- parsing and meaning -----------------------------------------------------------------------------


def test_parse_dialogue_reads_the_lines_and_names_what_is_wrong():
    text = 'Here it is:\n**Human:** "Could you pass the bowl?"\nRobot: which one?\n- human: the blue one.\nthanks!'
    assert dl.parse_dialogue(text, 1) == ("could you pass the bowl?", [("which one?", "the blue one.")])
    for bad, kind in (("human: a\nhuman: b\nhuman: c", "parse:speakers"), ("human: a\nagent: b", "parse:lines"),
                      ("human: a\nagent:\nhuman: c", "parse:empty"),
                      ("human: a\nagent: " + "x" * 300 + "\nhuman: c", "parse:overlong"),
                      ("no dialogue", "parse:lines")):
        with pytest.raises(dl.Rejected) as e:
            dl.parse_dialogue(bad, 1)
        assert e.value.kind == kind, (bad, e.value)
    assert dl.format_dialogue("r", [("q", "a")]) == "human: r\nagent: q\nhuman: a"


@pytest.mark.parametrize("answer,want", [("yes.", "yes"), ("affirmative.", "yes"), ("yep, that one.", "yes"),
                                        ("no, sorry.", "no"), ("that is not correct.", "no"), ("nah.", "no"),
                                        ("i don't think so.", "no"), ("the red one.", None), ("left, please", None)])
def test_polarity(answer, want):
    assert dl.polarity(answer) == want


def test_answer_fits_the_alternatives_its_question_offers():
    q = "is it the block near the top or the block at the bottom?"
    assert dl.answer_fits(q, "the one at the top.") and dl.answer_fits(q, "at the bottom")
    assert not dl.answer_fits(q, "the one on the right.") and not dl.answer_fits(q, "yes, that's it.")
    assert dl.answer_fits("the red one or the blue one?", "the blue one") and not dl.answer_fits(
        "the red one or the blue one?", "the green one")
    assert dl.answer_fits("is it the cup on the left?", "the one on the right.")  # no alternatives offered
    assert dl.answer_fits("the cup or the bowl?", "the bowl")  # alternatives without colour / side / ordinal words


def test_check_meaning_keeps_rewording_and_rejects_changed_answers():
    orig = [("is it the red one?", "no, the blue one."), ("the one on the left?", "yes.")]
    dl.check_meaning(orig, [("would that be the red one?", "nope, i'd like the blue one."),
                            ("is it the one at the left?", "yes, that's it.")])
    for new, kind in (([("is it the red one?", "yes, the blue one."), orig[1]], "meaning:polarity"),
                      ([("is it the red one?", "no, the green one."), orig[1]], "meaning:colour"),
                      ([orig[0], ("the one on the right?", "yes.")], "meaning:side"),
                      ([orig[0]], "parse:lines")):
        with pytest.raises(dl.Rejected) as e:
            dl.check_meaning(orig, new)
        assert e.value.kind == kind


# -- the batched chunk ---------------------------------------------------------------------------------


def test_polish_chunk_accepts_both_variants_with_one_call_per_step():
    llm, guesser = ScriptedLLM(), BowlGuesser()
    games = [_game(i) for i in range(5)]
    out, counts, examples = polish_chunk(llm, guesser, games, Settings())
    assert llm.calls == 4 and llm.prompts == 20 and guesser.rows == 10  # batched: one call per step
    assert counts["enriched/accepted"] == counts["simplified/accepted"] == counts["polished"] == 5
    r = out[0]
    assert r.request == "while cooking, give me the bowl" and r.turns == [("while cooking, is it the red one?",
                                                                           "while cooking, no, the blue one.")]
    assert [v["variant"] for v in r.meta["variants"]] == ["enriched", "simplified"]
    assert r.meta["polish"]["game"] == "img0-t1" and r.meta["polish"]["scenario"] in (
        "cooking dinner", "setting the table", "cleaning up")
    assert r.meta["polish"]["key_points"] == ["the person wants the bowl", "it is blue"]
    assert [v.request for v in rec_lib.variants(r)] == ["while cooking, give me the bowl",
                                                        "so, while cooking, give me the bowl"]
    assert len(examples) == 5 and examples[0]["verdicts"]["enriched"].startswith("accepted")
    # the scenario depends on (seed, game) alone
    again, _, _ = polish_chunk(ScriptedLLM(), BowlGuesser(), games[::-1], Settings())
    assert [g.meta["polish"]["scenario"] for g in again[::-1]] == [g.meta["polish"]["scenario"] for g in out]


class LineLLM(ScriptedLLM):
    """ScriptedLLM whose rewrites answer the one-line prompts (rewrite='lines') with a labelled line."""

    def _one(self, user):
        if "\nLine: " not in user:
            return super()._one(user)
        line = user.rsplit("\nLine: ", 1)[1]
        if self.mode == "empty" and line.startswith("no,"):
            return "\n\n"
        tag = "while cooking, " if "Situation:" in user else "so, "
        return f'New line: "{tag}{line}"\nI hope this helps.'


def test_polish_chunk_lines_rewrites_each_utterance_in_one_call():
    llm, guesser = LineLLM(), BowlGuesser()
    games = [_game(i, turns=(("is it the red one?", "no, the blue one."), ("on the left?", "yes."))) for i in range(3)]
    out, counts, _ = polish_chunk(llm, guesser, games, Settings(rewrite="lines"))
    assert llm.calls == 4 and llm.prompts == 3 + 3 + 2 * 3 * 5  # key points, scenarios, 5 lines a game twice
    assert counts["enriched/accepted"] == counts["simplified/accepted"] == 3
    assert out[0].request == "while cooking, give me the bowl"
    assert out[0].turns == [("while cooking, is it the red one?", "while cooking, no, the blue one."),
                            ("while cooking, on the left?", "while cooking, yes.")]
    assert rec_lib.variants(out[0])[1].request == "so, while cooking, give me the bowl"  # simplified from enriched
    # an empty rewritten line leaves its dialogue unparsable; the identity control repeats every line
    _, counts, _ = polish_chunk(LineLLM("empty"), BowlGuesser(), games, Settings(rewrite="lines"))
    assert counts["enriched/reject/parse:empty"] == 3 and counts["fallback_raw"] == 3
    _, counts, _ = polish_chunk(pr.IdentityLLM(), BowlGuesser(), games, Settings(rewrite="lines"))
    assert counts["enriched/reject/unchanged"] == counts["simplified/reject/unchanged"] == 3
    with pytest.raises(ValueError, match="rewrite must be one of"):
        Settings(rewrite="words")


@pytest.mark.parametrize("mode,reason", [("flip", "meaning:polarity"), ("short", "parse:lines"),
                                         ("lost", "ground:iou"), ("copy", "unchanged")])
def test_polish_chunk_rejects_with_reasons_and_falls_back(mode, reason):
    games = [_game(i) for i in range(3)]
    out, counts, _ = polish_chunk(ScriptedLLM(mode), BowlGuesser(), games, Settings(fallback="raw"))
    assert counts[f"enriched/reject/{reason}"] == 3
    if mode == "copy":
        assert counts["simplified/reject/unchanged"] == 3 and counts["fallback_raw"] == 3
    elif mode == "flip":  # the simplified rewrite of the raw dialogue is still fine
        assert counts["simplified/accepted"] == 3 and all(len(r.meta["variants"]) == 1 for r in out)
    else:
        assert counts["fallback_raw"] == 3 and [r.turns for r in out] == [g.turns for g in games]
        assert all(r.meta["polish"]["fallback"] and "variants" not in r.meta for r in out)
        dropped, c2, _ = polish_chunk(ScriptedLLM(mode), BowlGuesser(), games, Settings(fallback="drop"))
        assert dropped == [] and c2["dropped"] == 3


# -- training reads both variants ----------------------------------------------------------------------


def test_pick_variant_draws_every_variant_and_leaves_plain_records_alone():
    out, _, _ = polish_chunk(ScriptedLLM(), BowlGuesser(), [_game(0)], Settings())
    r = out[0]
    r.meta["variants"][1]["request"] = "the bowl, please"
    picks = {rec_lib.pick_variant(r, np.random.default_rng(s)).request for s in range(40)}
    assert picks == {"while cooking, give me the bowl", "the bowl, please"}
    plain, rng = _game(1), np.random.default_rng(0)
    assert rec_lib.pick_variant(plain, rng) is plain
    assert rng.integers(1 << 30) == np.random.default_rng(0).integers(1 << 30)  # drew nothing


def test_training_examples_read_both_variants(tokenizer, tmp_path):
    out, _, _ = polish_chunk(ScriptedLLM(), BowlGuesser(), [_game(0)], Settings())
    r = out[0]
    r.meta["variants"][0]["request"], r.meta["variants"][1]["request"] = "fetch the bowl", "pass the bowl"
    rec_lib.write_records(tmp_path / "polished_r1.arrayrecord", [r])
    c = common.base_config()
    c.model = ml_collections.ConfigDict({"image_size": 16, "max_enc_text_len": 128, "max_dec_len": 24})
    c.data.dir, c.data.mixture, c.data.tasks = str(tmp_path), {"polished_r1": 1.0}, {"guesser": 1.0}
    to_example = ip._ToExample(["polished_r1"], [str(tmp_path / "polished_r1.arrayrecord")], tokenizer, c, seed=0)
    texts = {"".join(tokenizer.decode(to_example(np.asarray([0, 0, e]))["enc_tokens"][1:]).split()) for e in range(24)}
    assert any("fetchthebowl" in t for t in texts) and any("passthebowl" in t for t in texts)


# -- the resumable run ---------------------------------------------------------------------------------


def _args(tmp_path, data, **kw):
    argv = ["--data", str(data), "--out", str(tmp_path / "out"), "--checkpoint", "unused", "--chunk", "2",
            "--no_progress"] + [x for k, v in kw.items() for x in (f"--{k}", str(v))]
    return polish_cli.build_parser().parse_args(argv)


def test_run_is_resumable_refuses_other_settings_and_merges(tmp_path):
    data = tmp_path / "selfplay_r1.arrayrecord"
    rec_lib.write_records(data, [_game(i) for i in range(5)])
    llm = ScriptedLLM()
    s = polish_cli.run(_args(tmp_path, data), llm=llm, guesser=BowlGuesser())
    assert s["chunks_done"] == 3 and s["merged"]["records"] == 5 and llm.calls == 12
    assert s["acceptance"]["enriched"] == 1.0 and s["rejections"]["enriched"] == {}
    merged = list(rec_lib.read_records(s["merged"]["path"]))
    assert [r.image_id for r in merged] == [f"img{i}-t1" for i in range(5)]
    assert len(polish_cli.read_examples(str(tmp_path / "out"))) == 5
    md = polish_cli.examples_markdown(str(tmp_path / "out"), 2).splitlines()
    assert len(md) == 4 and md[2].startswith("| img0-t1 | human: give me the bowl<br>agent: is it the red one?")
    assert "while cooking, give me the bowl" in md[2] and "accepted (IoU 1.00)" in md[2]
    # a crash lost the last chunk: the rerun redoes that chunk only, and the merge is the same
    stem = tmp_path / "out" / "parts" / "polished_r1-s000of001-c000002"
    (tmp_path / "out" / "parts" / f"{stem.name}.arrayrecord").unlink()
    llm2 = ScriptedLLM()
    s2 = polish_cli.run(_args(tmp_path, data), llm=llm2, guesser=BowlGuesser())
    assert llm2.calls == 4 and s2["merged"]["records"] == 5
    assert [r.to_bytes() for r in rec_lib.read_records(s2["merged"]["path"])] == [r.to_bytes() for r in merged]
    with pytest.raises(ValueError, match="num_scenarios: 3 there, 5 now"):
        polish_cli.run(_args(tmp_path, data, num_scenarios=5), llm=ScriptedLLM(), guesser=BowlGuesser())
    with open(tmp_path / "out" / "summary.json") as f:
        assert json.load(f)["counts"]["games"] == 5


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert polish_cli.main(["--out", str(tmp_path / "o"), "--data", str(tmp_path / "missing.arrayrecord"),
                            "--checkpoint", "x", "--llm", "local"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "missing.arrayrecord" in err[0]
