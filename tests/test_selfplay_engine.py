"""The batched self-play engine on tiny random models: batched games equal games played alone (also
with bucketed encoder padding), the turn cap and stop threshold, one batched model call per role per
turn whatever N and one image-feature call per game list, the external answerer, and per-role
checkpoints wired to the right roles."""

import io
import json
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from sinvig_jax.agent import Agent, prepare_image
from sinvig_jax.inference import ImageFeatures
from sinvig_jax.selfplay_engine import GameSpec, SelfPlayEngine, answerer_from_users, games_from_records, summarize

OPTIONS = {"max_batch": 8, "enc_buckets": (96,)}  # as tests/test_agent.py: shapes shared with it
BUCKETED = {"max_batch": 8, "enc_buckets": (64, 96)}  # as tests/test_agent.py
SIZES = [(40, 24), (24, 40), (32, 32), (50, 20)]


@pytest.fixture(scope="module")
def agents(tiny_inference_init, tokenizer):
    config, init = tiny_inference_init
    a = Agent(config, init(0), tokenizer, name="A", **OPTIONS)
    b = Agent(config, init(1), tokenizer, name="B", **OPTIONS)  # same architecture, other initial weights
    return a, b


def make_games(requests=(None, "give me the cup", None, "the ball please")) -> list[GameSpec]:
    rng = np.random.default_rng(0)
    games = []
    for i, ((w, h), req) in enumerate(zip(SIZES, requests, strict=True)):
        img = prepare_image(Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)))
        games.append(GameSpec(img, [2, 3, w // 2, h // 2 + 1], request=req, image_id=f"img{i}", target_index=i))
    return games


class StopAfter:
    """A stand-in stop predictor: p_yes = 1 once image `im` has had `turns_by_image[id(im)]` turns."""

    stop_threshold = 0.5

    def __init__(self, games, stop_turns):
        self.turns_by_image = {id(g.image): k for g, k in zip(games, stop_turns, strict=True)}
        self.calls = []

    def image_features(self, images):
        return ImageFeatures(jnp.zeros((len(images), 1)))

    def stop_batch(self, images, requests, turns, features=None):
        assert len(features) == len(images)
        self.calls.append(len(images))
        done = [len(t) >= self.turns_by_image[id(im)] for im, t in zip(images, turns, strict=True)]
        return np.asarray(done, np.float32)


def _same(r1, r2, rtol=0.0):
    assert (r1.request, r1.turns, r1.num_turns, r1.stopped_by) == (r2.request, r2.turns, r2.num_turns, r2.stopped_by)
    np.testing.assert_allclose(r1.stop_probs, r2.stop_probs, rtol=rtol)
    np.testing.assert_array_equal(r1.box, r2.box)


def test_batched_games_equal_games_played_alone(agents):
    a, _ = agents
    games = make_games()
    stopper = StopAfter(games, (0, 1, 2, 3))
    engine = SelfPlayEngine(a, stopper=stopper, max_turns=2)
    together = engine.play(games)
    assert [r.num_turns for r in together] == [0, 1, 2, 2]
    assert [r.stopped_by for r in together] == ["predictor", "predictor", "predictor", "cap"]
    assert [len(r.stop_probs) for r in together] == [1, 2, 3, 3]
    assert stopper.calls == [4, 3, 2]  # the batch shrinks as games end
    assert [r.request_from for r in together] == ["oracle", "given", "oracle", "given"]
    assert [(r.image_id, r.target_index, r.width, r.height) for r in together] == \
        [(f"img{i}", i, w, h) for i, (w, h) in enumerate(SIZES)]
    for r, (w, h) in zip(together, SIZES, strict=True):
        assert 0 <= r.box[0] <= r.box[2] <= w and 0 <= r.box[1] <= r.box[3] <= h and 0.0 <= r.iou <= 1.0
    for g, r in zip(games, together, strict=True):
        _same(engine.play([g])[0], r)
    json.dumps([r.to_json() for r in together])
    assert summarize(together)["mean_turns"] == pytest.approx(1.25)


def test_bucketed_padding_batched_equals_alone(tiny_checkpoint, monkeypatch):
    """Length buckets: a batch pads to its longest prompt, a game alone to its own, so shapes differ;
    the games still play the same (bucketed vs full padding: tests/test_agent.py)."""
    bucketed = Agent.load(tiny_checkpoint, **BUCKETED)
    games = make_games()[:2]
    lengths = set()
    orig = bucketed.role.generate
    monkeypatch.setattr(bucketed.role, "generate", lambda v, i, e, **kw: lengths.add(e.shape[1]) or orig(v, i, e, **kw))
    engine = SelfPlayEngine(bucketed, stop_threshold=1.01, max_turns=1)
    together = engine.play(games)
    for g, r in zip(games, together, strict=True):
        _same(engine.play([g])[0], r, rtol=1e-5)  # p_yes up to float32 summation order over the padded length
    assert lengths == {64, 96}


def test_turn_cap_and_stop_threshold(agents):
    a, _ = agents
    games = make_games()
    clear = SelfPlayEngine(a, stop_threshold=0.0).play(games)
    assert all(r.num_turns == 0 and r.stopped_by == "predictor" and len(r.stop_probs) == 1 for r in clear)
    capped = SelfPlayEngine(a, stop_threshold=1.01, max_turns=2).play(games)
    assert all(r.num_turns == 2 and r.stopped_by == "cap" and len(r.stop_probs) == 3 for r in capped)
    p0 = a.stop_batch([g.image for g in games], [r.request for r in capped], [[] for _ in games])
    np.testing.assert_allclose([r.stop_probs[0] for r in capped], p0, rtol=1e-6)
    # The paper's variant: no stop check before the first question.
    late = SelfPlayEngine(a, stop_threshold=0.0, stop_before_first=False).play(games)
    assert all(r.num_turns == 1 and len(r.stop_probs) == 1 for r in late)
    assert [r.turns[0] for r in late] == [r.turns[0] for r in capped]


def _count(monkeypatch, role):
    calls = {"generate": [], "stop_prob": [], "image_features": []}
    for name in calls:
        orig = getattr(role, name)

        def wrapped(variables, images, *args, _orig=orig, _name=name, **kw):
            if _name == "image_features":
                calls[_name].append(images.shape[0])
            else:  # every role call gets features, never pixels
                assert isinstance(images, ImageFeatures) and len(images) == args[0].shape[0]
                calls[_name].append(len(images))
            return _orig(variables, images, *args, **kw)

        monkeypatch.setattr(role, name, wrapped)
    return calls


def test_model_calls_are_batched(agents, monkeypatch):
    a, _ = agents
    engine = SelfPlayEngine(a, stop_threshold=1.01, max_turns=2)
    counts = {}
    for n in (1, 4):
        calls = _count(monkeypatch, a.role)
        engine.play(make_games(requests=[None] * 4)[:n])
        counts[n] = {k: len(v) for k, v in calls.items()}
        # request + (question + answer) per turn + the final boxes; a stop check before each question + at the
        # cap; the ResNet runs once, on every game's image (the batch bucket of n)
        assert counts[n] == {"generate": 1 + 2 * 2 + 1, "stop_prob": 3, "image_features": 1}
        assert set(calls["generate"]) == {n} and calls["image_features"] == [n]  # every call carries all games
        monkeypatch.undo()


def test_external_answerer_replaces_the_oracle(agents, monkeypatch):
    a, b = agents
    games = make_games(requests=["give me the cup"] * 4)

    class User:
        def __init__(self, i):
            self.i, self.heard = i, []

        def answer(self, question):
            self.heard.append(question)
            return f"user {self.i} answer {len(self.heard)}"

    users = [User(i) for i in range(4)]
    monkeypatch.setattr(b, "answer_batch", lambda *a, **k: pytest.fail("the model Oracle must not answer"))
    monkeypatch.setattr(b, "request_batch", lambda *a, **k: pytest.fail("requests were given"))
    seen = []
    fn = answerer_from_users(users)

    def answer_fn(idx, questions):
        seen.append(list(idx))
        return fn(idx, questions)

    results = SelfPlayEngine(a, oracle=b, stopper=StopAfter(games, (1, 2, 0, 2)), max_turns=2).play(
        games, answer_fn=answer_fn)
    assert seen == [[0, 1, 3], [1, 3]]
    for r, u in zip(results, users, strict=True):
        assert [q for q, _ in r.turns] == u.heard
        assert [ans for _, ans in r.turns] == [f"user {u.i} answer {k + 1}" for k in range(len(u.heard))]
    assert [r.num_turns for r in results] == [1, 2, 0, 2]


def test_roles_from_different_checkpoints(agents):
    a, b = agents
    games = make_games()
    results = SelfPlayEngine(a, guesser=b, oracle=b, stopper=a, stop_threshold=1.01, max_turns=1).play(games)
    differs = []
    for g, r in zip(games, results, strict=True):
        if g.request is None:
            assert r.request == b.request(g.image, g.target_box)
            differs.append(a.request(g.image, g.target_box) != r.request)
        q, ans = r.turns[0]
        assert q == a.ask(g.image, r.request, [])
        assert ans == b.answer(g.image, r.request, [], q, g.target_box)
        assert r.stop_probs[0] == pytest.approx(a.stop(g.image, r.request)[1], rel=1e-5)
        np.testing.assert_array_equal(r.box, b.ground(g.image, r.request, r.turns))
        differs += [b.ask(g.image, r.request, []) != q, a.answer(g.image, r.request, [], q, g.target_box) != ans,
                    not np.array_equal(a.ground(g.image, r.request, r.turns), r.box)]
    assert any(differs)  # the two models really play differently, so the wiring checks above mean something


def test_games_split_over_devices_equal_one_device(agents, tiny_inference_init, tokenizer, monkeypatch):
    """`devices=2` (data parallel: the weights on both, each call's rows split over them, a 1-row call
    whole on each) plays the same games as one device; a device count that does not divide the batch
    or exceeds the host's is refused."""
    a, _ = agents
    config, init = tiny_inference_init
    two = Agent(config, init(0), tokenizer, name="A2", devices=2, **OPTIONS)
    assert {d for leaf in jax.tree.leaves(two.variables) for d in leaf.devices()} == set(jax.devices()[:2])
    split = []
    orig = two.role.stop_prob

    def stop_prob(v, i, e):  # on the RoleModel both agents share: notes two's calls
        if len(e.sharding.device_set) == 2:
            split.append((e.shape[0], e.sharding.is_fully_replicated))
        return orig(v, i, e)

    monkeypatch.setattr(two.role, "stop_prob", stop_prob)
    games = make_games()[:2]
    for r1, r2 in zip(SelfPlayEngine(a, max_turns=0).play(games), SelfPlayEngine(two, max_turns=0).play(games),
                      strict=True):
        _same(r1, r2, rtol=1e-5)
    assert two.stop(games[1].image, "give me the cup")[1] == pytest.approx(a.stop(games[1].image, "give me the cup")[1],
                                                                             rel=1e-5)
    assert split == [(2, False), (1, True)]  # 2 rows: one on each device; 1 row: whole on both
    with pytest.raises(ValueError, match="multiple of the 3 devices"):
        Agent(config, init(0), tokenizer, devices=3, **OPTIONS)
    with pytest.raises(ValueError, match="local devices"):
        Agent(config, init(0), tokenizer, devices=len(jax.local_devices()) + 1, **OPTIONS)


def test_games_from_records():
    buf = io.BytesIO()
    Image.new("RGB", (30, 20)).save(buf, "PNG")
    rec = lambda target, request: types.SimpleNamespace(  # noqa: E731
        image=buf.getvalue(), image_id=f"r{target}", boxes=np.array([[0, 0, 5, 5], [10, 5, 20, 15]], np.float32),
        target=target, request=request)
    games = games_from_records([rec(1, "the right one"), rec(-1, "")], rng=0)
    assert (games[0].target_index, games[0].request) == (1, "the right one")
    np.testing.assert_array_equal(games[0].target_box, [10, 5, 20, 15])
    assert games[1].target_index in (0, 1) and games[1].request is None
    assert games_from_records([rec(1, "x")], use_requests=False)[0].request is None
