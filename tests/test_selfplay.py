"""`python -m sinvig_jax.selfplay`: the keep rule and the Records it writes (stand-in engine), and the
command on the tiny checkpoint: chunks published and merged, a crashed chunk replayed to the same
bytes, other settings refused by name, two shards giving the games of one, bad pool records named."""

import dataclasses
import io
import itertools
import json
import os
import types

import numpy as np
import pytest
from PIL import Image

from data_pipelines import records as rec_lib
from sinvig_jax import input_pipeline as ip
from sinvig_jax import selfplay
from tests.conftest import tiny_inference_config


def _png(w=32, h=24, seed=0) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)).save(buf, "PNG")
    return buf.getvalue()


def _pool_record(i: int, n_boxes: int = 3) -> rec_lib.Record:
    boxes = [[2 + 3 * k, 2, 8 + 3 * k, 10 + k] for k in range(n_boxes)]
    return rec_lib.Record(image=_png(seed=i), width=32, height=24, image_id=f"pool-{i}", boxes=boxes,
                          labels=[f"obj{k}" for k in range(n_boxes)], source="tabletop", meta={"scene": "hidden"})


def _write_pool(path, n: int) -> str:
    rec_lib.write_records(path, [_pool_record(i) for i in range(n)])
    return str(path)


class FakeEngine:
    """Plays every game at once; the final box is the target for games whose pool image id is even."""

    def __init__(self):
        self.calls = []

    def play(self, games):
        self.calls.append(len(games))
        out = []
        for g in games:
            hit = int(g.image_id.split("-")[1]) % 2 == 0
            box = np.asarray(g.target_box, np.float32) if hit else np.asarray([20, 14, 31, 23], np.float32)
            out.append(types.SimpleNamespace(
                image_id=g.image_id, target_index=g.target_index, request=f"the thing {g.target_index}",
                turns=[("is it red?", "yes")], stop_probs=[0.1, 0.9], num_turns=1, stopped_by="predictor",
                box=box, iou=1.0 if hit else 0.0))
        return out


class FakeCaptioner:
    def __init__(self):
        self.calls = []

    def caption_batch(self, images):
        self.calls.append(len(images))
        return [f"caption {k}" for k in range(len(images))]


SETTINGS = {"seed": 0, "games_per_image": 2, "min_iou": 0.5, "round": 1, "pool_name": "pool.arrayrecord",
            "skip_invalid": False}


def test_the_keep_rule_and_the_records_it_writes(tokenizer):
    pool = [_pool_record(i) for i in range(4)]
    engine, cap = FakeEngine(), FakeCaptioner()
    kept, counts = selfplay.play_chunk(engine, cap, pool, [0, 1, 2, 3], SETTINGS, {"guesser": "ckpt@1"})
    assert engine.calls == [8]  # one batched call for the chunk's 4 images x 2 games
    assert cap.calls == [2]  # one caption per image with a kept game
    assert (counts["games"], counts["kept"], counts["turns"]) == (8, 4, 8)
    assert sorted(r.meta["pool"]["index"] for r in kept) == [0, 0, 2, 2]
    for r in kept:
        i = r.meta["pool"]["index"]
        assert r.target in selfplay.game_targets(3, i, 0, 2) and r.image_id == f"pool-{i}-t{r.target}"
        assert r.source == "selfplay_r1" and r.request == f"the thing {r.target}" and r.turns == [("is it red?", "yes")]
        assert r.caption.startswith("caption ") and r.meta["selfplay"]["roles"] == {"guesser": "ckpt@1"}
        assert "scene" not in r.meta  # the pool's hidden annotations stay behind
        np.testing.assert_array_equal(r.boxes, pool[i].boxes)
        r.validate(require_dialogue=True)
    # the targets of an image: distinct, and fixed by (seed, pool index) alone
    assert selfplay.game_targets(5, 7, 0, 5) == selfplay.game_targets(5, 7, 0, 5)
    assert sorted(selfplay.game_targets(5, 7, 0, 5)) == [0, 1, 2, 3, 4]
    assert selfplay.game_targets(5, 7, 0, 2) != selfplay.game_targets(5, 7, 1, 2) or \
        selfplay.game_targets(5, 7, 0, 2) != selfplay.game_targets(5, 7, 2, 2)
    # a kept game is training data: the pipeline makes its examples
    cfg = tiny_inference_config(tokenizer.path, tokenizer.vocab_size)
    exs = ip.expand_record(kept[0], tokenizer, cfg, np.random.default_rng(0))
    assert {ip.TASKS[int(e["task_id"])].value for e in exs} >= {"guesser", "questioner", "oracle_answer"}


def test_answers_fit_drops_hit_games_whose_answers_miss_the_question():
    class OrEngine(FakeEngine):
        def play(self, games):  # pool image 0: an answer beside the question; 2: one of its alternatives
            out = super().play(games)
            for r in out:
                bad = r.image_id == "pool-0"
                r.turns = [("is it the cup near the top or the cup at the bottom?",
                            "the one on the right." if bad else "the one at the top.")]
            return out

    pool = [_pool_record(i) for i in range(4)]
    kept, counts = selfplay.play_chunk(OrEngine(), None, pool, [0, 1, 2, 3], {**SETTINGS, "answers_fit": True}, {})
    assert sorted(r.meta["pool"]["index"] for r in kept) == [2, 2] and counts["unfit_answers"] == 2
    kept, counts = selfplay.play_chunk(OrEngine(), None, pool, [0, 1, 2, 3], SETTINGS, {})  # off: the hit rule alone
    assert len(kept) == 4 and "unfit_answers" not in counts


def test_dialogue_needed_keeps_the_hit_games_that_the_request_alone_misses():
    class Guesser:  # on the request alone: on target for pool images 0 and 1, off it for 2 and 3
        def __init__(self):
            self.calls = []

        def ground_batch(self, images, requests, turns):
            self.calls.append((len(images), turns))
            return np.stack([np.asarray(self.targets[r], np.float32) if r.split("/")[0] in ("pool-0", "pool-1")
                             else np.asarray([20, 14, 31, 23], np.float32) for r in requests])

    class Engine(FakeEngine):
        def play(self, games):
            out = super().play(games)
            for r, g in zip(out, games, strict=True):  # every game hits; pool image 3 asked nothing
                r.box, r.iou, r.target_box = np.asarray(g.target_box, np.float32), 1.0, g.target_box
                r.request = f"{g.image_id}/{g.target_index}"
                self.guesser.targets[r.request] = g.target_box
                if g.image_id == "pool-3":
                    r.turns, r.num_turns = [], 0
            return out

    engine = Engine()
    engine.guesser = Guesser()
    engine.guesser.targets = {}
    pool = [_pool_record(i) for i in range(4)]
    kept, counts = selfplay.play_chunk(engine, None, pool, [0, 1, 2, 3], {**SETTINGS, "dialogue_needed": True}, {})
    assert sorted(r.meta["pool"]["index"] for r in kept) == [2, 2] and counts["dialogue_not_needed"] == 6
    assert engine.guesser.calls == [(8, [[]] * 8)]  # one batched call, every game without its dialogue
    kept, counts = selfplay.play_chunk(engine, None, pool, [0, 1, 2, 3], SETTINGS, {})  # off: every hit
    assert len(kept) == 8 and "dialogue_not_needed" not in counts


def test_oracle_user_has_the_worlds_truthful_user_state_requests_and_answer(tiny_world):
    class AskingEngine(FakeEngine):
        def play(self, games, answer_fn=None):  # asks each game one question and keeps the user's answers
            self.requests = [g.request for g in games]
            answers = answer_fn(list(range(len(games))), ["what color is it?"] * len(games))
            out = super().play(games)
            for r, g, a in zip(out, games, answers, strict=True):
                r.request, r.turns = g.request, [("what color is it?", a)]
            return out

    pool = list(itertools.islice(rec_lib.read_records(os.path.join(tiny_world["dir"], "unlabeled.arrayrecord")), 4))
    settings = {**SETTINGS, "oracle_user": True}
    engine = AskingEngine()
    roles = {"oracle": "the world's scripted user"}
    kept, counts = selfplay.play_chunk(engine, None, pool, [0, 1, 2, 3], settings, roles)
    assert all(engine.requests) and len(engine.requests) == counts["games"] == 8
    scenes = {r.image_id: r.meta["scene"] for r in pool}
    for r in kept:  # the truthful answer names the target's colour, read from the pool's scene graph
        colour = scenes[r.meta["pool"]["image_id"]]["objects"][r.target]["colour"]
        assert colour in r.turns[0][1], (r.turns, colour)
        assert r.meta["selfplay"]["roles"]["oracle"] == "the world's scripted user"
    again = AskingEngine()
    selfplay.play_chunk(again, None, pool, [0, 1, 2, 3], settings, {})
    assert again.requests == engine.requests  # seeded by (seed, pool index, target): the same users
    with pytest.raises(selfplay.SelfPlayError, match="--oracle_user: .*scene graph"):
        selfplay.play_chunk(AskingEngine(), None, [dataclasses.replace(_pool_record(0), meta={})], [0], settings, {})


def test_bad_pool_records_are_named_or_skipped_and_counted():
    bad = _pool_record(1)
    bad.boxes = np.asarray([[0, 0, 40, 10]], np.float32)  # outside the 32x24 image
    pool = [_pool_record(0), bad, _pool_record(2, n_boxes=0)]
    with pytest.raises(rec_lib.InvalidRecordError, match=r"pool record 1: .*outside the 32x24 image.*--skip_invalid"):
        selfplay.play_chunk(FakeEngine(), None, pool, [0, 1, 2], SETTINGS, {})
    kept, counts = selfplay.play_chunk(FakeEngine(), None, pool, [0, 1, 2], {**SETTINGS, "skip_invalid": True}, {})
    assert (counts["invalid_records"], counts["no_boxes"], counts["games"], len(kept)) == (1, 1, 2, 2)
    assert all(r.caption == "" for r in kept)  # no captioner


def test_the_command_resumes_refuses_other_settings_and_shards(tiny_checkpoint, tmp_path, capsys):
    def _run(out, pool, *extra):
        return selfplay.main(["--checkpoint", tiny_checkpoint, "--pool", pool, "--out", str(out), "--chunk", "2",
                              "--min_iou", "-1", "--no_progress", *extra])

    pool = _write_pool(tmp_path / "pool.arrayrecord", 5)
    out = tmp_path / "sp"
    # --min_iou -1 keeps every game of the random model, so the records are there to compare
    assert _run(out, pool) == 0
    summary = json.loads(capsys.readouterr().out)
    assert (summary["chunks_done"], summary["chunks_total"], summary["games"], summary["kept"]) == (3, 3, 5, 5)
    merged = out / "selfplay_r1.arrayrecord"
    first = merged.read_bytes()
    assert len(list(rec_lib.read_records(merged))) == 5
    metrics = [json.loads(line) for line in open(out / "logs" / "s000" / "metrics.jsonl")]
    assert [m["step"] for m in metrics] == [2, 4, 5]

    # a crash lost chunk 1 (and the merge): the rerun plays that chunk alone, to the same bytes
    os.remove(out / "parts" / "selfplay_r1-s000of001-c000001.arrayrecord")
    os.remove(merged)
    assert _run(out, pool) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["this_run"]["games"] == 2 and summary["games"] == 5
    metrics = [json.loads(line) for line in open(out / "logs" / "s000" / "metrics.jsonl")]
    assert [m["step"] for m in metrics] == [2, 4, 5, 5]  # the step: the shard's games done so far, all runs
    assert merged.read_bytes() == first

    # other settings into the same output are refused, naming what differs
    assert _run(out, pool, "--seed", "1") == 2
    assert "seed: 0 there, 1 now" in capsys.readouterr().err

    # two shards give the games of one
    sharded = tmp_path / "sp2"
    assert _run(sharded, pool, "--num_shards", "2", "--shard", "0") == 0
    assert "merged" not in json.loads(capsys.readouterr().out)
    assert selfplay.main(["--out", str(sharded), "--merge"]) == 2
    assert "1 of 3 chunks are not done yet" in capsys.readouterr().err
    assert _run(sharded, pool, "--num_shards", "2", "--shard", "1") == 0
    capsys.readouterr()
    assert selfplay.main(["--out", str(sharded), "--merge"]) == 0
    capsys.readouterr()
    key = lambda r: (r.meta["pool"]["index"], r.target, r.request, tuple(r.turns))  # noqa: E731
    assert sorted(map(key, rec_lib.read_records(sharded / "selfplay_r1.arrayrecord"))) == \
        sorted(map(key, rec_lib.read_records(merged)))

    # a missing pool file is named
    assert _run(tmp_path / "sp3", str(tmp_path / "nope.arrayrecord")) == 2
    assert "nope.arrayrecord" in capsys.readouterr().err
