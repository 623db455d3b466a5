"""LLM backends: the GGUF loader and JAX Llama (on a tiny random GGUF written with gguf's writer), the
completion cache, and the OpenAI-compatible client against a loopback server started here."""

from __future__ import annotations

import http.server
import io
import json
import os
import socket
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from sinvig_jax import llm as llm_lib
from sinvig_jax.llm import LLM, LLMError

# ------------------------------------------------------------------------------------------------------
# A tiny Llama GGUF: byte-level BPE trained here, random weights, one Q8_0 and one Q4_1 tensor.

TINY = dict(d=64, layers=2, heads=4, kv_heads=2, head_dim=16, ffn=128, ctx=96, theta=10000.0, eps=1e-5)
SYSTEM = "You are a tiny test model."
_TEXTS = ["give me the red cup please", "which one is it? the left one", "pass the blue bowl, 2 or 3",
          "do you mean the big box near the plate", "yes, that one on the table", "no, the green bottle"]


def _train_bpe(vocab_size: int = 320):
    from tokenizers import Tokenizer, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.Digits(individual_digits=True),
                                                 pre_tokenizers.ByteLevel(add_prefix_space=False)])
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=["<|endoftext|>", "<|im_start|>",
                                  "<|im_end|>"], initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
                                  show_progress=False)
    tok.train_from_iterator(_TEXTS * 20, trainer)
    model = json.loads(tok.to_str())["model"]
    tokens = [t for t, _ in sorted(model["vocab"].items(), key=lambda kv: kv[1])]
    merges = [m if isinstance(m, str) else " ".join(m) for m in model["merges"]]
    return tokens, merges


def write_tiny_gguf(path: str, seed: int = 0) -> dict[str, np.ndarray]:
    """Writes the tiny model; returns its tensors (float32, GGUF's numpy layout) as the reader will see them."""
    import gguf

    tokens, merges = _train_bpe()
    V, c = len(tokens), TINY
    rng = np.random.default_rng(seed)
    w = gguf.GGUFWriter(path, "llama")
    w.add_block_count(c["layers"])
    w.add_context_length(c["ctx"])
    w.add_embedding_length(c["d"])
    w.add_feed_forward_length(c["ffn"])
    w.add_head_count(c["heads"])
    w.add_head_count_kv(c["kv_heads"])
    w.add_rope_freq_base(c["theta"])
    w.add_layer_norm_rms_eps(c["eps"])
    w.add_vocab_size(V)
    w.add_rope_dimension_count(c["head_dim"])
    w.add_tokenizer_model("gpt2")
    w.add_tokenizer_pre("smollm")
    w.add_token_list(tokens)
    w.add_token_types([3 if t.startswith("<|") else 1 for t in tokens])
    w.add_token_merges(merges)
    w.add_bos_token_id(1)
    w.add_eos_token_id(2)
    w.add_chat_template("{% for message in messages %}{% if loop.first and messages[0]['role'] != 'system' %}"
                        "{{ '<|im_start|>system\n" + SYSTEM + "<|im_end|>\n' }}{% endif %}...")
    d, H, Hkv, D, F = c["d"], c["heads"], c["kv_heads"], c["head_dim"], c["ffn"]
    shapes = {"token_embd.weight": (V, d), "output_norm.weight": (d,)}
    for i in range(c["layers"]):
        shapes.update({f"blk.{i}.attn_norm.weight": (d,), f"blk.{i}.attn_q.weight": (H * D, d),
                       f"blk.{i}.attn_k.weight": (Hkv * D, d), f"blk.{i}.attn_v.weight": (Hkv * D, d),
                       f"blk.{i}.attn_output.weight": (d, H * D), f"blk.{i}.ffn_norm.weight": (d,),
                       f"blk.{i}.ffn_gate.weight": (F, d), f"blk.{i}.ffn_up.weight": (F, d),
                       f"blk.{i}.ffn_down.weight": (d, F)})
    quantized = {"token_embd.weight": gguf.GGMLQuantizationType.Q8_0,
                 "blk.0.ffn_up.weight": gguf.GGMLQuantizationType.Q4_1}
    seen = {}
    for name, shape in shapes.items():
        if len(shape) == 1:
            a = (1.0 + 0.1 * rng.standard_normal(shape)).astype(np.float32)
        else:
            a = (rng.standard_normal(shape) * (1.0 if "embd" in name else 1.5 / np.sqrt(shape[1]))).astype(np.float32)
        if name in quantized:
            q = gguf.quants.quantize(a, quantized[name])
            w.add_tensor(name, q, raw_dtype=quantized[name])
            a = gguf.quants.dequantize(q, quantized[name])
        else:
            w.add_tensor(name, a)
        seen[name] = a
    w.write_header_to_file()
    w.write_kv_data_to_file()
    w.write_tensors_to_file()
    w.close()
    return seen


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("gguf") / "tiny.gguf")
    tensors = write_tiny_gguf(path)
    llm = llm_lib.make(f"local:{path}", max_batch=8)
    return path, tensors, llm


def _prompts(llm, n: int = 5) -> list[list[int]]:
    """n prompts of 9..16 tokens (one prompt bucket), rendered as ChatML-free raw ids."""
    ids = llm.tokenizer.encode(" ".join(_TEXTS))
    rng = np.random.default_rng(1)
    return [ids[s : s + int(k)] for s, k in zip(rng.integers(0, 20, n), rng.integers(9, 17, n), strict=True)]


# ------------------------------------------------------------------------------------------------------
# A float64 NumPy reference read straight off the GGUF tensors: llama.cpp's RoPE on adjacent pairs.


def reference_logits(t: dict[str, np.ndarray], ids: list[int]) -> np.ndarray:
    c = TINY
    H, Hkv, D = c["heads"], c["kv_heads"], c["head_dim"]
    t = {k: v.astype(np.float64) for k, v in t.items()}

    def rms(x, w):
        return x / np.sqrt(np.mean(x * x, -1, keepdims=True) + c["eps"]) * w

    def rope_pairs(x):  # x [T, heads, D]: rotate (2j, 2j+1) by pos * theta^(-2j/D)
        pos = np.arange(x.shape[0])[:, None, None]
        ang = pos * c["theta"] ** (-np.arange(0, D, 2) / D)
        a, b = x[..., 0::2], x[..., 1::2]
        out = np.empty_like(x)
        out[..., 0::2], out[..., 1::2] = a * np.cos(ang) - b * np.sin(ang), a * np.sin(ang) + b * np.cos(ang)
        return out

    x = t["token_embd.weight"][ids]
    T = len(ids)
    causal = np.tril(np.ones((T, T), bool))
    for i in range(c["layers"]):
        p = f"blk.{i}."
        h = rms(x, t[p + "attn_norm.weight"])
        q = rope_pairs((h @ t[p + "attn_q.weight"].T).reshape(T, H, D))
        k = rope_pairs((h @ t[p + "attn_k.weight"].T).reshape(T, Hkv, D))
        v = (h @ t[p + "attn_v.weight"].T).reshape(T, Hkv, D)
        heads = []
        for j in range(H):
            kv = j // (H // Hkv)
            s = np.where(causal, q[:, j] @ k[:, kv].T / np.sqrt(D), -np.inf)
            s = np.exp(s - s.max(-1, keepdims=True))
            heads.append((s / s.sum(-1, keepdims=True)) @ v[:, kv])
        x = x + np.concatenate(heads, -1) @ t[p + "attn_output.weight"].T
        h = rms(x, t[p + "ffn_norm.weight"])
        g, u = h @ t[p + "ffn_gate.weight"].T, h @ t[p + "ffn_up.weight"].T
        x = x + (g / (1 + np.exp(-g)) * u) @ t[p + "ffn_down.weight"].T
    return rms(x, t["output_norm.weight"]) @ t["token_embd.weight"].T


def reference_greedy(t, ids: list[int], max_tokens: int, eos: int = 2, never=(0, 1)) -> list[int]:
    out = []
    for _ in range(max_tokens):
        logits = reference_logits(t, ids + out)[-1]
        logits[list(never)] = -np.inf
        nxt = int(np.argmax(logits))
        if nxt == eos:
            break
        out.append(nxt)
    return out


# ------------------------------------------------------------------------------------------------------
# Loader, model, decoding.


def test_loader_reads_metadata_and_matches_reference_forward(tiny):
    import jax.numpy as jnp

    from sinvig_jax.llm import gguf_loader, llama

    path, tensors, _ = tiny
    model = gguf_loader.load(path)
    cfg = model.config
    assert (cfg.d_model, cfg.n_layers, cfg.n_heads, cfg.n_kv_heads, cfg.head_dim, cfg.ffn_dim, cfg.context_length) \
        == (64, 2, 4, 2, 16, 128, 96)
    assert cfg.rope_theta == 10000.0 and abs(cfg.norm_eps - 1e-5) < 1e-9
    assert cfg.vocab_size == model.tokenizer.vocab_size
    assert model.params["output"] is None  # tied output
    ids = model.tokenizer.encode("give me the red cup, 12 or 3")
    want = reference_logits(tensors, ids)
    got = llama.forward(model.params, cfg, jnp.asarray([ids]), jnp.arange(len(ids))[None],
                        jnp.ones((1, len(ids)), bool))[0]
    np.testing.assert_allclose(np.asarray(got), want, atol=2e-4 * np.abs(want).max())


def test_cached_greedy_equals_full_forward_and_batch_equals_one_by_one(tiny):
    path, tensors, llm = tiny
    prompts = _prompts(llm)
    batch = llm.generate(prompts, max_tokens=12)  # 5 rows in a bucket of 8, left-padded
    assert llm.last_timing["calls"] == 1 and llm.last_timing["new_tokens"] == sum(map(len, batch))
    for p, out in zip(prompts, batch, strict=True):
        assert out == reference_greedy(tensors, p, 12)
        assert out == llm.generate([p], max_tokens=12)[0]
    assert len({tuple(o) for o in batch}) > 1  # not a degenerate model
    split = llm_lib.make(f"local:{path}", max_batch=2)  # 5 prompts -> chunks of 2, 2, 1
    assert split.generate(prompts, max_tokens=12) == batch and split.last_timing["calls"] == 3


def test_a_shared_prompt_prefix_runs_once_and_changes_nothing(tiny):
    """Prompts that start alike (a system prompt, a template): the common prefix (rounded down to 16 tokens)
    is prefilled once and its K/V shared by the rows; the completions are the reference's, and those of
    the backend with sharing off."""
    from sinvig_jax.llm.local import shared_prefix

    path, tensors, llm = tiny
    head = (llm.tokenizer.encode(" ".join(_TEXTS)) * 2)[:37]
    prompts = [head + p[:k] for p, k in zip(_prompts(llm), (3, 9, 5, 12, 1), strict=True)]
    assert shared_prefix(prompts, 32) == 32 and shared_prefix(prompts, 33) == 0 and shared_prefix(prompts, 0) == 0
    assert shared_prefix([head[:20], head[:20]], 16) == 16  # each prompt keeps a token of its own
    out = llm.generate(prompts, max_tokens=10)
    assert llm.last_timing["shared_prefix_tokens"] == 32
    for p, o in zip(prompts, out, strict=True):
        assert o == reference_greedy(tensors, p, 10)
    off = llm_lib.make(f"local:{path}", min_shared_prefix=0)
    assert off.generate(prompts, max_tokens=10) == out and off.last_timing["shared_prefix_tokens"] == 0
    assert llm.generate(prompts, max_tokens=10, temperature=1.0, seed=3) == off.generate(
        prompts, max_tokens=10, temperature=1.0, seed=3)


def test_sampling_is_deterministic_per_seed_and_batch_invariant(tiny):
    _, _, llm = tiny
    prompts = _prompts(llm)
    a = llm.generate(prompts, max_tokens=12, temperature=1.0, seed=3)
    assert a == llm.generate(prompts, max_tokens=12, temperature=1.0, seed=3)
    assert a[2] == llm.generate([prompts[2]], max_tokens=12, temperature=1.0, seed=3)[0]
    assert a != llm.generate(prompts, max_tokens=12, temperature=1.0, seed=4)
    assert a != llm.generate(prompts, max_tokens=12)  # not greedy


def test_stop_at_eos_off_makes_exactly_max_tokens(tiny):
    _, _, llm = tiny
    outs = llm.generate(_prompts(llm, 3), max_tokens=16, stop_at_eos=False)
    assert [len(o) for o in outs] == [16, 16, 16]


def test_context_limit_is_checked_or_truncated_left(tiny):
    path, tensors, llm = tiny
    long = (llm.tokenizer.encode(" ".join(_TEXTS)) * 3)[:90]
    with pytest.raises(ValueError, match="context of 96 tokens"):
        llm.generate([long], max_tokens=12)
    left = llm_lib.make(f"local:{path}", truncate="left")
    assert left.generate([long], max_tokens=12) == llm.generate([long[-84:]], max_tokens=12)


def test_tokenizer_round_trip_and_pre_tokenizer(tiny):
    _, _, llm = tiny
    tok = llm.tokenizer
    text = "Give me the réd cup — 2024 of them 🙂 <|im_end|>\n\tok"
    ids = tok.encode(text)
    assert tok.decode(ids) == text
    assert 2 not in ids and tok.im_end == 2  # typed ChatML markers stay text
    assert [tok.tokens[i] for i in tok.encode("2024")] == ["2", "0", "2", "4"]  # digits one by one
    assert "".join(tok.tokens[i] for i in tok.encode("the red")) == "theĠred"  # GPT-2 byte-level spaces


def test_chatml_rendering(tiny):
    _, _, llm = tiny
    tok = llm.tokenizer
    enc = tok.encode
    assert tok.default_system == SYSTEM
    got = tok.render_chat([{"role": "user", "content": "hi there"}])
    want = ([1, *enc("system\n" + SYSTEM), 2, *enc("\n"), 1, *enc("user\nhi there"), 2, *enc("\n"),
             1, *enc("assistant\n")])
    assert got == want
    text = "".join("<|im_start|>" if i == 1 else "<|im_end|>" if i == 2 else tok.decode([i]) for i in got)
    assert text == (f"<|im_start|>system\n{SYSTEM}<|im_end|>\n<|im_start|>user\nhi there<|im_end|>\n"
                    f"<|im_start|>assistant\n")
    own = tok.render_chat([{"role": "system", "content": "Be brief."}, {"role": "user", "content": "hi"}])
    assert own[: len(enc("system\nBe brief.")) + 1] == [1, *enc("system\nBe brief.")]
    with pytest.raises(ValueError, match="text only"):
        tok.render_chat([{"role": "user", "content": [{"type": "image", "image": b"x"}]}])


def test_complete_returns_decoded_text(tiny):
    _, _, llm = tiny
    prompts = ["which one?", [{"role": "system", "content": "Be brief."}, {"role": "user", "content": "the cup"}]]
    texts = llm.complete(prompts, max_tokens=8)
    ids = [llm.tokenizer.render_chat(llm_lib.as_messages(p)) for p in prompts]
    assert texts == [llm.tokenizer.decode(o) for o in llm.generate(ids, max_tokens=8)]
    assert all(texts)
    assert llm.name.startswith("local:tiny.gguf:") and not llm.accepts_images


def test_make_specs():
    with pytest.raises(ValueError, match="unknown LLM spec"):
        llm_lib.make("gpt4")
    remote = llm_lib.make("openai:qwen2.5-7b@http://127.0.0.1:8000/v1", max_concurrency=2)
    assert remote.name == "openai:qwen2.5-7b@http://127.0.0.1:8000/v1" and remote.accepts_images
    assert remote.url == "http://127.0.0.1:8000/v1/chat/completions"
    with pytest.raises(FileNotFoundError):
        llm_lib.make("local:/nonexistent/model.gguf")


# ------------------------------------------------------------------------------------------------------
# The completion cache.


class CountingLLM(LLM):
    name = "fake:counting"

    def __init__(self):
        self.calls, self.prompts = 0, 0

    def complete(self, prompts, *, max_tokens=256, temperature=0.0, seed=0):
        self.calls += 1
        self.prompts += len(prompts)
        return [f"{llm_lib.as_messages(p)[-1]['content']!s}|{max_tokens}|{temperature}|{seed}" for p in prompts]


def test_cache_answers_repeats_without_the_backend(tmp_path):
    fake = CountingLLM()
    llm = llm_lib.cached(fake, str(tmp_path / "c"))
    prompts = ["a", "b", "a", [{"role": "user", "content": "c"}]]
    first = llm.complete(prompts, max_tokens=5)
    assert (fake.calls, fake.prompts, llm.misses, llm.hits) == (1, 3, 3, 0)  # "a" twice: sent once
    again = llm_lib.cached(fake, str(tmp_path / "c"))  # a resumed run: a new process would see the same
    assert again.complete(prompts, max_tokens=5) == first == ["a|5|0.0|0", "b|5|0.0|0", "a|5|0.0|0", "c|5|0.0|0"]
    assert (fake.calls, again.hits, again.misses, len(again)) == (1, 4, 0, 3)
    again.complete(["a", "d"], max_tokens=5)
    assert (fake.calls, fake.prompts, again.hits, again.misses) == (2, 4, 5, 1)  # only the miss was sent


def test_cache_keys_differ_with_settings_backend_and_images():
    from sinvig_jax.llm.cache import cache_key

    png = b"\x89PNG\r\n\x1a\n" + b"1" * 10
    base = cache_key("b", "hi", 5, 0.0, 0)
    variants = [cache_key("b", "hi", 5, 0.0, 1), cache_key("b", "hi", 5, 0.7, 0), cache_key("b", "hi", 6, 0.0, 0),
                cache_key("other", "hi", 5, 0.0, 0), cache_key("b", "ho", 5, 0.0, 0),
                cache_key("b", [{"role": "system", "content": "hi"}], 5, 0.0, 0),
                cache_key("b", [{"role": "user", "content": [{"type": "image", "image": png}]}], 5, 0.0, 0),
                cache_key("b", [{"role": "user", "content": [{"type": "image", "image": png + b"2"}]}], 5, 0.0, 0)]
    assert len({base, *variants}) == 1 + len(variants)
    assert base == cache_key("b", [{"role": "user", "content": "hi"}], 5, 0.0, 0)


_KILLED_WRITER = textwrap.dedent("""
    import os, signal, sys, threading, time
    from sinvig_jax.llm import LLM, cached

    class Big(LLM):
        name = "fake:big"
        def complete(self, prompts, **kw):
            if len(prompts) > 1:  # the second batch: die once its rows are being written
                threading.Thread(target=lambda: (time.sleep(0.05), os.kill(os.getpid(), signal.SIGKILL))).start()
            return [p + "x" * 2000 for p in prompts]

    llm = cached(Big(), sys.argv[1])
    llm.complete(["kept"])
    print("committed", flush=True)
    llm.complete([f"p{i}" for i in range(60000)])
    print("not killed", flush=True)
""")


def test_cache_survives_a_killed_write(tmp_path):
    directory = str(tmp_path / "c")
    proc = subprocess.run([sys.executable, "-c", _KILLED_WRITER, directory], capture_output=True, text=True,
                          timeout=120, env={**os.environ, "PYTHONPATH": os.getcwd()})
    assert proc.returncode == -9 and proc.stdout.strip() == "committed", (proc.returncode, proc.stdout, proc.stderr)
    fake = CountingLLM()
    fake.name = "fake:big"
    llm = llm_lib.cached(fake, directory)
    import sqlite3

    assert sqlite3.connect(llm.path).execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert llm.complete(["kept"]) == ["kept" + "x" * 2000] and fake.calls == 0
    assert len(llm) in (1, 60001)  # the killed batch is all there or not at all


# ------------------------------------------------------------------------------------------------------
# The OpenAI-compatible client against a loopback server.


class _Server:
    """An OpenAI-protocol server whose behaviour is chosen by the request's model name."""

    def __init__(self):
        self.lock = threading.Lock()
        self.requests: list[dict] = []
        self.in_flight = self.max_in_flight = 0
        self.flaky_left = 0
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def _send(self, code: int, body, content_type: str = "application/json"):
                data = body if isinstance(body, bytes) else json.dumps(body).encode()
                self._done()  # before a byte goes out: the client may send its next request once it reads this
                self.send_response(code)
                self.send_header("Content-Type", content_type)
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def do_POST(self):
                req = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with outer.lock:
                    outer.requests.append({**req, "auth": self.headers.get("Authorization"), "path": self.path})
                    outer.in_flight += 1
                    outer.max_in_flight = max(outer.max_in_flight, outer.in_flight)
                self._counted = True
                try:
                    outer.answer(self, req)
                finally:
                    self._done()

            def _done(self):
                """This request leaves the in-flight count (once)."""
                if getattr(self, "_counted", False):
                    self._counted = False
                    with outer.lock:
                        outer.in_flight -= 1

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    @staticmethod
    def reply(text: str, finish: str = "stop") -> dict:
        return {"choices": [{"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": finish}]}

    def answer(self, h, req):
        model, last = req["model"], req["messages"][-1]["content"]
        if h.path != "/v1/chat/completions":
            return h._send(404, {"error": {"message": f"no route {h.path}"}})
        if model == "echo":  # later prompts answer sooner, so replies arrive out of order
            time.sleep(0.02 * (8 - int(last.split()[-1]) % 8))
            return h._send(200, self.reply(f"echo {last}"))
        if model == "inspect":
            return h._send(200, self.reply(json.dumps(req)))
        if model == "secure":
            if h.headers.get("Authorization") != "Bearer good-key-1234":
                return h._send(401, {"error": {"message": "Incorrect API key provided"}})
            return h._send(200, self.reply("welcome"))
        if model == "flaky":
            with self.lock:
                self.flaky_left -= 1
                fail = self.flaky_left >= 0
            return h._send(503, {"error": {"message": "overloaded"}}) if fail else h._send(200, self.reply("ok"))
        if model == "bad-request":
            return h._send(400, {"error": {"message": "max_tokens too large"}})
        if model == "garbage":
            return h._send(200, b"<html>gateway</html>", "text/html")
        if model == "nochoices":
            return h._send(200, {"object": "chat.completion", "choices": []})
        if model == "vision-q":
            return h._send(200, self.reply('Robot: "Do you mean the RED cup on the left?" I see two cups.\nmore'))
        if model == "filtered":
            return h._send(200, self.reply("", finish="content_filter"))
        return h._send(404, {"error": {"message": f"The model `{model}` does not exist"}})

    def count(self, model: str) -> int:
        return sum(r["model"] == model for r in self.requests)


@pytest.fixture(scope="module")
def server():
    s = _Server()
    yield s
    s.httpd.shutdown()
    s.httpd.server_close()


def _client(server, model, **kw):
    kw.setdefault("backoff_s", 0.01)
    return llm_lib.make(f"openai:{model}@{server.url}", **kw)


def test_http_batch_is_concurrent_and_in_order(server):
    llm = _client(server, "echo", max_concurrency=4)
    prompts = [f"prompt {i}" for i in range(12)]
    with server.lock:  # the module's server has served other tests' requests: count this batch's alone
        server.in_flight = server.max_in_flight = 0
    assert llm.complete(prompts) == [f"echo prompt {i}" for i in range(12)]  # in order, though later ones answer sooner
    assert 1 < server.max_in_flight <= 4  # overlapped, within the limit (wall time is the machine's, not asserted)


def test_http_passes_settings_key_and_images(server, monkeypatch):
    import base64

    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (2, 2), (255, 0, 0)).save(buf, format="PNG")
    png = buf.getvalue()
    monkeypatch.setenv("MY_TEST_KEY", "sekrit")
    llm = _client(server, "inspect", key_env="MY_TEST_KEY")
    prompt = [{"role": "system", "content": "Ask one question."},
              {"role": "user", "content": [{"type": "text", "text": "which cup?"}, {"type": "image", "image": png}]}]
    sent = json.loads(llm.complete([prompt], max_tokens=17, temperature=0.5, seed=9)[0])
    assert (sent["max_tokens"], sent["temperature"], sent["seed"]) == (17, 0.5, 9)
    assert sent["messages"][0] == {"role": "system", "content": "Ask one question."}
    text, image = sent["messages"][1]["content"]
    assert text == {"type": "text", "text": "which cup?"} and image["type"] == "image_url"
    head, data = image["image_url"]["url"].split(",", 1)
    assert head == "data:image/png;base64" and base64.b64decode(data) == png
    assert server.requests[-1]["auth"] == "Bearer sekrit"
    monkeypatch.delenv("MY_TEST_KEY")
    llm.complete(["no key"])
    assert server.requests[-1]["auth"] is None  # local servers want none
    with pytest.raises(ValueError, match="PNG or JPEG"):
        llm.complete([[{"role": "user", "content": [{"type": "image", "image": b"GIF89a"}]}]])


def test_http_retries_503_then_succeeds_but_not_400(server):
    server.flaky_left = 2
    before = server.count("flaky")
    assert _client(server, "flaky", retries=3).complete(["x"]) == ["ok"]
    assert server.count("flaky") - before == 3
    server.flaky_left = 10
    with pytest.raises(LLMError, match="HTTP 503 .* after 3 tries: overloaded"):
        _client(server, "flaky", retries=2).complete(["x"])
    before = server.count("bad-request")
    with pytest.raises(LLMError, match="HTTP 400 .*max_tokens too large"):
        _client(server, "bad-request", retries=3).complete(["x"])
    assert server.count("bad-request") - before == 1


def test_http_bad_key_names_its_variable_not_the_secret(server, monkeypatch):
    monkeypatch.setenv("LAB_LLM_KEY", "wrong-secret-9876")
    with pytest.raises(LLMError, match=r"rejected the key \.\.\.9876 from \$LAB_LLM_KEY \(HTTP 401") as e:
        _client(server, "secure", key_env="LAB_LLM_KEY", retries=3).complete(["x"])
    assert "wrong-secret" not in str(e.value)
    monkeypatch.delenv("LAB_LLM_KEY")
    with pytest.raises(LLMError, match=r"no key \(\$LAB_LLM_KEY is not set\)"):
        _client(server, "secure", key_env="LAB_LLM_KEY").complete(["x"])
    monkeypatch.setenv("LAB_LLM_KEY", "good-key-1234")
    assert _client(server, "secure", key_env="LAB_LLM_KEY").complete(["x"]) == ["welcome"]


def test_http_errors_model_missing_malformed_refused_down(server):
    with pytest.raises(LLMError, match="model 'no-such-model' not found"):
        _client(server, "no-such-model").complete(["x"])
    with pytest.raises(LLMError, match="not JSON"):
        _client(server, "garbage").complete(["x"])
    with pytest.raises(LLMError, match="no choices"):
        _client(server, "nochoices").complete(["x"])
    with pytest.raises(LLMError, match="refused the prompt .*content_filter"):
        _client(server, "filtered").complete(["x"])
    assert _client(server, "filtered", on_refusal="empty").complete(["x", "y"]) == ["", ""]
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    down = llm_lib.make(f"openai:m@http://127.0.0.1:{port}/v1", retries=1, backoff_s=0.01)
    with pytest.raises(LLMError, match=rf"cannot reach the LLM server at http://127.0.0.1:{port}/v1 .*refused"):
        down.complete(["x"])


def test_http_behind_the_cache(server, tmp_path):
    llm = llm_lib.cached(_client(server, "echo", max_concurrency=4), str(tmp_path / "c"))
    before = server.count("echo")
    first = llm.complete(["q 1", "q 2"])
    assert llm.complete(["q 2", "q 1"]) == first[::-1] and server.count("echo") - before == 2


def test_llm_questioner_sends_image_and_dialogue(server):
    import base64

    from PIL import Image

    from sinvig_jax.llm.questioner import LLMQuestioner, clean_question

    q = LLMQuestioner(_client(server, "vision-q"), max_side=32)
    image = Image.new("RGB", (64, 48), (0, 128, 255))
    got = q.ask_batch([image, np.zeros((20, 30, 3), np.uint8)], ["give me the cup", "the bowl"],
                      [[("the red one?", "yes")], []], features=q.image_features([image]).take([0, 1]))
    assert got == ["do you mean the red cup on the left?"] * 2
    sent = [r for r in server.requests if r["model"] == "vision-q"]
    first = next(r for r in sent if "give me the cup" in json.dumps(r))
    assert first["messages"][0]["role"] == "system" and first["max_tokens"] == q.max_tokens
    image_part, text_part = first["messages"][1]["content"]
    head, data = image_part["image_url"]["url"].split(",", 1)
    assert head == "data:image/jpeg;base64" and Image.open(io.BytesIO(base64.b64decode(data))).size == (32, 24)
    assert text_part["text"] == ('The person said: "give me the cup"\nThe dialogue so far:\nrobot: the red one?\n'
                                 'person: yes\nYour next question:')
    assert clean_question("\n  Question: which one, the big bowl?  ") == "which one, the big bowl?"
    with pytest.raises(ValueError, match="image-capable"):
        LLMQuestioner(CountingLLM())


# ------------------------------------------------------------------------------------------------------
# The real SmolLM2-135M-Instruct weights (the llm extra).


@pytest.mark.slow
def test_smollm2_real_weights():
    llm = llm_lib.make("local")
    tok = llm.tokenizer
    assert (llm.config.n_layers, llm.config.d_model, llm.config.n_heads, llm.config.n_kv_heads) == (30, 576, 9, 3)
    ids = tok.encode("Hello, world! In 2024")
    assert [tok.tokens[i] for i in ids] == ["Hello", ",", "Ġworld", "!", "ĠIn", "Ġ", "2", "0", "2", "4"]
    assert ids[:4] == [19556, 28, 905, 17] and tok.eos_id == tok.im_end == 2
    texts = llm.complete(["What is the capital of France?", "Name a colour of the sky."], max_tokens=32)
    assert "Paris" in texts[0] and "blue" in texts[1].lower(), texts
