"""The interactive agent on a tiny random model: cached decoding equals full forward passes, reused
image features and bucketed encoder padding give the same outputs as the plain path, the step obeys
the stop decision, boxes come back in pixels of the original (non-square) image, online correction
changes the Guesser's context, inputs are validated, and the chat CLI runs on a script."""

import io
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from sinvig_jax import agent as agent_lib
from sinvig_jax import tokenizer as tk
from sinvig_jax.agent import Agent, AgentInputError
from sinvig_jax.checkpoint import CheckpointNotFoundError
from sinvig_jax.inference import ImageFeatures, RoleModel
from sinvig_jax.prompts import Task

REQUEST = "give me the red cup"
OPTIONS = {"max_batch": 8, "enc_buckets": (96,)}  # one text length: fewer shapes to compile
BUCKETED = {"max_batch": 8, "enc_buckets": (64, 96)}  # the test prompts (31-71 tokens) use both
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def noise_image(w: int, h: int, seed: int = 0) -> Image.Image:
    return Image.fromarray(np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8))


@pytest.fixture(scope="module")
def agent(tiny_checkpoint):
    return Agent.load(tiny_checkpoint, **OPTIONS)


def _uncached_greedy(agent, images, enc, max_len, kind):
    """Greedy decoding by a full forward pass over the whole prefix at every step (no cache). The
    decoder is causal, so the prefix is right-padded to one length (one compile) and read at `step`."""
    model, v = agent.role.model, agent.variables
    forward = jax.jit(lambda v, i, e, d: model.apply(v, i, e, d, train=False))
    vocab = agent.config.model.vocab_size
    is_bin = (np.arange(vocab) >= tk.BIN_OFFSET) & (np.arange(vocab) < tk.FIRST_TEXT_ID)
    dec = np.zeros((images.shape[0], agent.config.model.max_dec_len), np.int32)
    dec[:, 0] = tk.BOS_ID
    done = np.zeros(images.shape[0], bool)
    out = []
    for step in range(max_len):
        logits = np.asarray(forward(v, images, enc, jnp.asarray(dec)))[:, step].copy()
        logits[:, [tk.PAD_ID, tk.BOS_ID]] = -np.inf
        if kind == "text":
            logits[:, is_bin] = -np.inf
        else:
            allowed = is_bin if step < 4 else (np.arange(vocab) == tk.EOS_ID)
            logits[:, ~allowed] = -np.inf
        nxt = np.where(done, tk.PAD_ID, logits.argmax(-1)).astype(np.int32)
        out.append(nxt)
        done |= nxt == tk.EOS_ID
        dec[:, step + 1] = nxt
    return np.stack(out, 1)


def _two_queries(agent, task=Task.QUESTIONER):
    """Pixels [2, 16, 16, 3] and encoder tokens [2, 96] (the agent's one text bucket) of two dialogues."""
    images = jnp.asarray(np.stack([agent_lib.prepare_image(noise_image(30, 20, s)).pixels(16) for s in (1, 2)]))
    enc = np.zeros((2, 96), np.int32)
    for i, turns in enumerate([(), [("which one", "the left one")]]):
        ids = agent.encoder_tokens(task, REQUEST, turns)
        enc[i, :len(ids)] = ids
    return images, jnp.asarray(enc)


def test_cached_decoding_equals_uncached(agent):
    images, enc = _two_queries(agent)
    # The agent's own decode options (max_len 6 for text; a box is always 4 bins + EOS): shared compiles.
    for kind, max_len in (("text", agent.max_text_len), ("box", 5)):
        opts = {"max_len": max_len, "beam_size": 1} if kind == "text" else {"beam_size": 1}
        tokens, _ = agent.role.generate(agent.variables, images, enc, kind=kind, **opts)
        np.testing.assert_array_equal(np.asarray(tokens), _uncached_greedy(agent, images, enc, max_len, kind))


def test_image_features_reuse_equals_pixels(agent):
    """Every role call on precomputed ImageFeatures gives what the same call on the pixels gives (the
    features are the first half of `encode`, so the ResNet can run once per image)."""
    role, v = agent.role, agent.variables
    images, enc = _two_queries(agent)
    feats = role.image_features(v, images)
    assert isinstance(feats, ImageFeatures) and len(feats) == 2 and feats.feats.shape[:3] == (2, 2, 2)
    # The agent's decode options, as in test_cached_decoding_equals_uncached (shared compiles).
    for kind, opts in (("text", {"max_len": agent.max_text_len}), ("box", {})):
        want, got = (role.generate(v, x, enc, kind=kind, beam_size=1, **opts) for x in (images, feats))
        np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(want[0]))
        np.testing.assert_allclose(np.asarray(got[1]), np.asarray(want[1]), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(role.stop_prob(v, feats, enc)), np.asarray(role.stop_prob(v, images, enc)),
                               rtol=1e-6)
    # Rows taken on the device are the features of those images; the agent's own features agree.
    np.testing.assert_array_equal(np.asarray(feats.take([1, 0, 1]).feats), np.asarray(feats.feats)[[1, 0, 1]])
    ims = [agent_lib.prepare_image(noise_image(30, 20, s)) for s in (1, 2)]
    np.testing.assert_allclose(np.asarray(agent.image_features(ims).feats), np.asarray(feats.feats), rtol=1e-6,
                               atol=1e-6)


def test_image_features_of_a_batchnorm_model_use_running_stats(tiny_inference):
    """norm='batch': features must be computed in inference mode, exactly as `encode` does."""
    from sinvig_jax.models import build_model, init_variables

    config, _ = tiny_inference
    cfg = config.model.copy_and_resolve_references()
    cfg.norm = "batch"
    model = build_model(cfg)
    role = RoleModel(model)
    images = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (2, 16, 16, 3)).astype(np.float32))
    enc = jnp.asarray(np.array([[tk.BOS_ID, 40, 41, 42, 0, 0, 0, 0]] * 2, np.int32))

    @jax.jit  # one compile for all of it
    def run(key):
        v = init_variables(model, key)
        # Running statistics far from these images' batch statistics, so train-mode features would differ.
        v = {**v, "batch_stats": jax.tree.map(lambda x: x + 0.5, v["batch_stats"])}
        feats = role.image_features(v, images)
        train_feats = model.apply(v, images, train=True, method=model.image_features, mutable=["batch_stats"])[0]
        return role.encode(v, images, enc)[0], role.encode(v, feats, enc)[0], feats.feats, train_feats

    want, got, feats, train_feats = map(np.asarray, run(jax.random.key(0)))
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    assert np.abs(train_feats - feats).max() > 1e-3


def test_bucketed_encoder_padding_equals_full_padding(tiny_checkpoint, agent):
    """Length buckets pad short prompts to less than max_enc_text_len; outputs are the same as with
    every prompt padded to 96 (the pads are masked out of every attention)."""
    assert Agent.load(tiny_checkpoint).enc_buckets == (16, 24, 32, 48, 64, 96)  # the default
    bucketed = Agent.load(tiny_checkpoint, **BUCKETED)
    imgs = [noise_image(40, 24, 1), noise_image(24, 40, 2)]
    turns = [(), [("is it the red one?", "no, the blue one")]]
    lengths = [len(agent.encoder_tokens(Task.STOP, REQUEST, t)) for t in turns]
    assert agent_lib.bucket(max(lengths), bucketed.enc_buckets) < 96  # a shorter shape really is used
    feats = bucketed.image_features(imgs)
    args = (imgs, [REQUEST] * 2, turns)
    np.testing.assert_allclose(bucketed.stop_batch(*args, features=feats), agent.stop_batch(*args), rtol=1e-5)
    assert bucketed.ask_batch(*args, features=feats) == agent.ask_batch(*args)
    np.testing.assert_array_equal(bucketed.ground_batch(*args, features=feats), agent.ground_batch(*args))


def test_step_obeys_the_stop_decision(tiny_checkpoint, agent):
    img = noise_image(40, 24)
    _, p = agent.stop(img, REQUEST)
    always_box = Agent.load(tiny_checkpoint, stop_threshold=0.0, **OPTIONS)
    never_clear = Agent.load(tiny_checkpoint, stop_threshold=1.01, **OPTIONS)
    reply = always_box.step(img, REQUEST)
    assert reply.kind == "box" and reply.text is None and reply.box.shape == (4,)
    assert reply.p_yes == pytest.approx(p) and 0.0 <= p <= 1.0 and reply.latency_s > 0
    turns = []
    for k in range(never_clear.max_turns):  # questions until max_turns (2), then the box
        reply = never_clear.step(img, REQUEST, turns)
        assert reply.kind == "question" and reply.text == agent.ask(img, REQUEST, turns) and reply.box is None
        turns.append((reply.text, f"answer {k}"))
    reply = never_clear.step(img, REQUEST, turns)
    assert reply.kind == "box"
    np.testing.assert_array_equal(reply.box, agent.ground(img, REQUEST, turns))


def test_step_uses_the_threshold_on_p_yes(agent, monkeypatch):
    img = noise_image(40, 24)
    for p, kind in ((0.7, "box"), (0.3, "question")):
        monkeypatch.setattr(agent, "stop_batch", lambda ims, rs, ts, features=None, p=p: np.full(len(ims), p,
                                                                                                  np.float32))
        reply = agent.step(img, REQUEST)
        assert (reply.kind, reply.p_yes) == (kind, pytest.approx(p))


def test_ground_returns_pixels_of_the_original_image(agent):
    wide, tall = noise_image(64, 20, 3), noise_image(18, 50, 4)
    boxes = agent.ground_batch([wide, tall], [REQUEST, REQUEST], [(), ()])
    for box, (w, h) in zip(boxes, [(64, 20), (18, 50)], strict=True):
        assert box.shape == (4,) and box[0] <= box[2] and box[1] <= box[3]
        assert 0 <= box[0] and box[2] <= w and 0 <= box[1] and box[3] <= h
    # The model sees a 16x16 warp; its bins are scaled by the ORIGINAL width and height.
    im = agent_lib.prepare_image(wide)
    ids = np.zeros((1, 96), np.int32)  # the agent's one text bucket
    e = agent.encoder_tokens(Task.GUESSER, REQUEST)
    ids[0, :len(e)] = e
    tokens, _ = agent.role.generate(agent.variables, jnp.asarray(im.pixels(16)[None]), jnp.asarray(ids),
                                    kind="box", beam_size=1)
    bins = np.asarray(tokens)[0, :4] - tk.BIN_OFFSET
    x = np.sort(bins[[0, 2]]) / 999 * 64
    y = np.sort(bins[[1, 3]]) / 999 * 20
    np.testing.assert_allclose(boxes[0], [x[0], y[0], x[1], y[1]], rtol=1e-5)
    np.testing.assert_array_equal(agent.ground(wide, REQUEST), boxes[0])  # single == batched
    np.testing.assert_array_equal(agent.ground(np.asarray(wide), REQUEST), boxes[0])  # array input


def test_online_correction_extends_the_context(agent):
    img = noise_image(40, 24)
    turns = [("is it the left one?", "no")]
    first = agent.ground(img, REQUEST, turns)
    reply = agent.correct(img, REQUEST, turns, first, "No, the one next to the bowl")
    assert reply.kind == "box" and reply.turns == (*turns, (agent_lib.CORRECTION_QUESTION,
                                                            "No, the one next to the bowl"))
    before = agent.encoder_tokens(Task.GUESSER, REQUEST, turns)
    after = agent.encoder_tokens(Task.GUESSER, REQUEST, reply.turns)
    assert not np.array_equal(before, after)
    text = agent.tokenizer.encode("the one next to the bowl")
    assert any(list(after[i:i + len(text)]) == text for i in range(len(after)))
    assert not any(list(before[i:i + len(text)]) == text for i in range(len(before)))
    np.testing.assert_array_equal(reply.box, agent.ground(img, REQUEST, reply.turns))
    again = agent.correct(img, REQUEST, reply.turns, reply.box, "the small one")
    assert len(again.turns) == 3 and again.turns[-1][1] == "the small one"


def test_input_validation(agent, tmp_path):
    img = noise_image(40, 24)
    bad_images = [(12345, "unsupported image type"), (np.zeros((4, 40, 3), np.uint8), "at least"),
                  (np.zeros((0, 5, 3), np.uint8), "empty"), (np.zeros((20, 20, 2), np.uint8), "HxW"),
                  (np.full((20, 20, 3), 2.0), r"\[0, 1\]"), (b"not a png", "do not decode"), (b"", "empty"),
                  (str(tmp_path / "missing.png"), "does not exist"), (Image.new("RGB", (0, 0)), "at least")]
    for bad, match in bad_images:
        with pytest.raises(AgentInputError, match=match):
            agent.ground(bad, REQUEST)
    with pytest.raises(AgentInputError, match="empty request"):
        agent.step(img, "   ")
    with pytest.raises(AgentInputError, match="answer of turn 0"):
        agent.ask(img, REQUEST, [("which one?", "")])
    with pytest.raises(AgentInputError, match="pair"):
        agent.ask(img, REQUEST, ["which one?"])
    with pytest.raises(AgentInputError, match="at most"):
        agent.ground(img, REQUEST, [("q", "a")] * (agent_lib.MAX_HISTORY_TURNS + 1))
    with pytest.raises(AgentInputError, match="correction"):
        agent.correct(img, REQUEST, [], [1, 1, 10, 10], " ")
    with pytest.raises(tk.BoxError, match="outside"):
        agent.correct(img, REQUEST, [], [1, 1, 100, 10], "the left one")
    with pytest.raises(tk.BoxError, match="finite"):
        agent.correct(img, REQUEST, [], [1, 1, np.nan, 10], "the left one")
    with pytest.raises(tk.BoxError, match="outside"):
        agent.request(img, [0, 0, 41.5, 10])
    with pytest.raises(tk.BoxError, match="degenerate"):
        agent.answer(img, REQUEST, [], "which one?", [5, 5, 5, 9])
    with pytest.raises(AgentInputError, match="differ in length"):
        agent.stop_batch([img, img], [REQUEST], [(), ()])
    with pytest.raises(AgentInputError, match="list of images"):
        agent.caption_batch(img)
    # Long histories within the limit are truncated by the prompt (oldest turns first), never an error.
    long = [(f"is it number {k}?", "no") for k in range(agent_lib.MAX_HISTORY_TURNS)]
    assert len(agent.encoder_tokens(Task.GUESSER, REQUEST, long)) <= agent.max_enc_len
    assert agent.ground(img, REQUEST, long).shape == (4,)
    # Every image type gives the same model input.
    buf = io.BytesIO()
    img.save(buf, "PNG")
    path = tmp_path / "img.png"
    path.write_bytes(buf.getvalue())
    ref = agent_lib.prepare_image(img).pixels(16)
    for form in (buf.getvalue(), str(path), np.asarray(img), np.asarray(img) / 255.0, img.convert("RGBA")):
        np.testing.assert_allclose(agent_lib.prepare_image(form).pixels(16), ref, atol=1e-5)


def test_load_errors(tiny_checkpoint, tmp_path, tokenizer):
    with pytest.raises(CheckpointNotFoundError):
        Agent.load(str(tmp_path / "nothing"))
    with pytest.raises(FileNotFoundError, match="tokenizer"):
        Agent.load(tiny_checkpoint, tokenizer_path=str(tmp_path / "missing.model"))
    a = Agent.load(tiny_checkpoint, tokenizer_path=tokenizer.path, beam_size=2, max_turns=4)
    assert (a.beam_size, a.max_turns, a.stop_threshold, a.max_text_len) == (2, 4, 0.5, 6)


def test_random_agent_leaves_the_callers_config_alone(tiny_inference, tokenizer):
    """Agent.random fills a reply-embedding model's turn markers from the tokenizer on its own copy."""
    config = tiny_inference[0].copy_and_resolve_references()
    config.model.reply_embed = True
    a = Agent.random(config, tokenizer, seed=1, **OPTIONS)
    assert not config.model.get("turn_markers")  # the caller's config is unchanged
    assert a.config.model.turn_markers and a.config.model.reply_embed


def test_buckets():
    assert agent_lib.power_of_two_buckets(64) == (1, 2, 4, 8, 16, 32, 64)
    assert agent_lib.power_of_two_buckets(96, 32) == (32, 64, 96)
    assert agent_lib.length_buckets(96) == (16, 24, 32, 48, 64, 96)
    assert agent_lib.length_buckets(512) == (16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512)
    assert agent_lib.length_buckets(20) == (16, 20) and agent_lib.length_buckets(10) == (10,)
    assert [agent_lib.bucket(n, (1, 2, 4, 8)) for n in (1, 3, 5, 8)] == [1, 4, 8, 8]


def test_cheapest_cover_against_brute_force():
    import itertools

    cover = agent_lib.cheapest_cover
    linear = {1: 9.0, 2: 14.0, 4: 28.0, 8: 48.0, 16: 69.0, 32: 130.0, 64: 400.0}  # a CPU's shape: 64 > 2 x 32
    assert cover(18, linear) == (16, 2) and cover(64, linear) == (32, 32) and cover(16, linear) == (16,)
    assert cover(0, linear) == () and cover(1, linear) == (1,)
    flat = {1: 1.0, 2: 1.0, 4: 1.0, 8: 1.0}  # an accelerator's shape: one padded call, whatever the rows
    assert cover(5, flat) == (8,) and cover(8, flat) == (8,) and cover(9, flat) == (8, 1)
    for costs in (linear, flat, {1: 3.0, 4: 5.0, 8: 12.0}):
        for n in range(1, 20):
            got = cover(n, costs)
            assert sum(got) >= n and list(got) == sorted(got, reverse=True)
            best = min(sum(costs[b] for b in combo) for k in range(1, n + 1)
                       for combo in itertools.combinations_with_replacement(sorted(costs), k) if sum(combo) >= n)
            assert sum(costs[b] for b in got) == pytest.approx(best), (n, got)
    with pytest.raises(ValueError):
        cover(3, {})


def test_chat_cli_with_scripted_answers(tiny_checkpoint, tmp_path):
    img_path = tmp_path / "scene.png"
    noise_image(48, 32, 5).save(img_path)
    out_dir = tmp_path / "out"
    # threshold > 1: the agent asks max_turns (2) questions, then answers with a box; the third line is
    # an online correction (a second box); EOF ends the session.
    script = "the red one\nthe left one\nno, the other one\n"
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu", XLA_FLAGS="")
    proc = subprocess.run([sys.executable, "-m", "sinvig_jax.chat", "--checkpoint", tiny_checkpoint, "--image",
                           str(img_path), "--request", REQUEST, "--out_dir", str(out_dir), "--stop_threshold",
                           "1.01", "--no_warmup"],
                          input=script, capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = proc.stdout
    assert out.count("agent (question") == 2 and out.count("agent (box") == 2, out
    assert out.count("latency") >= 4 and "correction" in out
    pngs = sorted(out_dir.glob("scene_box*.png"))
    assert [p.name for p in pngs] == ["scene_box1.png", "scene_box2.png"]
    original = np.asarray(Image.open(img_path).convert("RGB"))
    for p in pngs:
        drawn = np.asarray(Image.open(p).convert("RGB"))
        assert drawn.shape == original.shape  # drawn on the original size, not the model's 16 px
        assert (np.abs(drawn.astype(int) - original).sum(-1) > 0).any()
        assert str(p) in out
