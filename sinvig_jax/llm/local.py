"""The offline backend: a Llama GGUF model run in process by JAX, batched, jitted and KV-cached.

    llm = LocalLLM(path, max_batch=64)                 # or sinvig_jax.llm.make("local")
    texts = llm.complete(prompts, max_tokens=128)     # ChatML prompts, greedy at temperature 0

One call renders every prompt with the model's ChatML template, sorts them by length and splits them into
chunks of at most `max_batch`; each chunk is left-padded to a bucketed shape (rows, prompt length and
`max_tokens` each rounded up to a power of two, so a run compiles a handful of programs, never one per
call; prompt lengths and rows also take 1.5x powers of two, `bucket`) and goes through two jitted programs:

- prefill: every prompt token but the last through all layers at once, filling the K/V cache;
- decode: one `lax.while_loop` (`sinvig_jax.decoding.greedy`) that feeds each row's last prompt token at
  step 0 and its own outputs after that, until every row emitted EOS (`<|im_end|>`) or `max_tokens`; no
  host round-trip inside. `max_tokens` is a traced value: tokens at step >= max_tokens are forced to EOS,
  so a bucket of 128 serves max_tokens 65..128 at the cost of one step.

Sampling (temperature > 0) is the Gumbel-max trick on top of greedy, argmax(logits + T * g), with g drawn
from fold_in(PRNGKey(seed), step) and shared by every row: a prompt's completion depends on (prompt,
max_tokens, temperature, seed) only, never on the other prompts of its batch or on its row, which is what
the completion cache assumes. Temperature 0 is plain greedy.
"""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from sinvig_jax import decoding
from sinvig_jax.llm import gguf_loader, llama
from sinvig_jax.llm.base import LLM, Prompt, as_messages

_MIN_PROMPT_BUCKET = 16
_MIN_TOKENS_BUCKET = 8
_SHARED_PREFIX_MULTIPLE = 16


def bucket(n: int, minimum: int = 1, maximum: int | None = None, *, fine: bool = True) -> int:
    """The smallest bucket >= max(n, minimum), capped at `maximum` (which must still hold n).

    Buckets are powers of two and, when `fine`, also 1.5x powers of two (16, 24, 32, 48, 64, 96, ...), so a
    padded shape wastes at most a third instead of a half while a run still compiles a handful of shapes.
    """
    n = max(int(n), int(minimum), 1)
    b = 1 << (n - 1).bit_length()
    if fine and b >= 4 and 3 * b // 4 >= n:
        b = 3 * b // 4
    return b if maximum is None else max(min(b, maximum), int(n))


@functools.partial(jax.jit, static_argnames=("cfg", "cache_len"))
def _prefill(params, tokens, positions, valid, prefix, *, cfg: llama.LlamaConfig, cache_len: int):
    return llama.prefill(params, cfg, tokens, positions, valid, cache_len, prefix)


def shared_prefix(prompts: Sequence[Sequence[int]], minimum: int, multiple: int = _SHARED_PREFIX_MULTIPLE) -> int:
    """The number of leading tokens every prompt shares, rounded down to `multiple` (so a run compiles few
    shapes) and leaving each prompt at least one token of its own; 0 when that is under `minimum` (or
    `minimum` is 0: sharing off)."""
    if minimum <= 0 or not prompts:
        return 0
    first, n = prompts[0], min(len(p) for p in prompts) - 1
    for p in prompts[1:]:
        n = min(n, next((i for i, (a, b) in enumerate(zip(first[:n], p[:n], strict=True)) if a != b), n))
    n -= n % multiple
    return n if n >= minimum else 0


@functools.partial(jax.jit, static_argnames=("cfg", "prompt_len", "max_len", "sampling", "eos_id", "bos_id"))
def _decode(params, cache, max_tokens, temperature, key, *, cfg: llama.LlamaConfig, prompt_len: int,
            max_len: int, sampling: bool, eos_id: int, bos_id: int):
    """Greedy (or Gumbel-max sampling) from the prefilled cache; tokens int32 [B, max_len], EOS then PAD."""
    cache_len = cache["k"][0].shape[2]
    slots = jnp.arange(cache_len)

    def tokens_to_logits(ids, cache, step):
        ids = jnp.where(step == 0, cache["last"], ids[:, 0])
        slot = prompt_len - 1 + step
        # a row's own tokens start at `start`; slots below `prefix` hold the prompt prefix all rows share
        key_valid = ((slots[None] < cache["prefix"]) | (slots[None] >= cache["start"][:, None])) & (slots[None] <= slot)
        return llama.decode_step(params, cfg, ids, cache["length"] - 1 + step, slot, cache, key_valid)

    def mask_fn(step, tokens, vocab_size):
        ids = jnp.arange(vocab_size)
        mask = jnp.where((step >= max_tokens) & (ids != eos_id), decoding.NEG_INF, 0.0)[None]
        if sampling:
            mask = mask + temperature * jax.random.gumbel(jax.random.fold_in(key, step), (1, vocab_size))
        return mask

    batch = cache["last"].shape[0]
    return decoding.greedy(tokens_to_logits, cache, batch_size=batch, max_len=max_len, bos_id=bos_id,
                           eos_id=eos_id, logit_mask_fn=mask_fn).tokens


class LocalLLM(LLM):
    """A Llama GGUF model (ChatML) in JAX on the default device.

    Options: `max_batch` (rows per jitted call; larger requests are split; 64 rows decode a step in about the
    time of 32 on a 2-core CPU, as XLA's matmuls are far from peak at 32 rows), `truncate` ("error": a prompt
    that does not fit the context with its max_tokens raises ValueError; "left": its oldest tokens are
    dropped), `dtype` of weights and activations ("float32"; "bfloat16" halves memory but is slower on
    CPUs without bf16 units), `min_shared_prefix` (the tokens that every prompt of a chunk starts with, the
    system prompt and a template's fixed text, are run once for the chunk and their K/V shared by its rows
    when there are at least this many; 0 runs every row's prompt in full).
    """

    accepts_images = False

    def __init__(self, path: str, *, max_batch: int = 64, truncate: str = "error", dtype: str = "float32",
                 min_shared_prefix: int = 32):
        if truncate not in ("error", "left"):
            raise ValueError(f"truncate must be 'error' or 'left', got {truncate!r}")
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        model = gguf_loader.load(path)
        self.config, self.tokenizer, self.path = model.config, model.tokenizer, model.path
        self.name = f"local:{model.identity}"
        self.max_batch, self.truncate = int(max_batch), truncate
        if min_shared_prefix < 0:
            raise ValueError(f"min_shared_prefix must be >= 0, got {min_shared_prefix}")
        self.min_shared_prefix = int(min_shared_prefix)
        self._dtype = jnp.dtype(dtype)
        self._params = jax.tree.map(lambda a: jnp.asarray(a, self._dtype), model.params)
        self._lock = threading.Lock()
        #: wall and process CPU seconds of the last `generate` call (prefill vs decode, all chunks), its prompt
        #: and generated token counts and number of chunks: for benchmarks and logs
        self.last_timing: dict[str, float] = {}

    def complete(self, prompts: Sequence[Prompt], *, max_tokens: int = 256, temperature: float = 0.0,
                 seed: int = 0) -> list[str]:
        ids = [self.tokenizer.render_chat(as_messages(p)) for p in prompts]
        outs = self.generate(ids, max_tokens=max_tokens, temperature=temperature, seed=seed)
        return [self.tokenizer.decode(o) for o in outs]

    def generate(self, prompt_ids: Sequence[Sequence[int]], *, max_tokens: int, temperature: float = 0.0,
                 seed: int = 0, stop_at_eos: bool = True) -> list[list[int]]:
        """New token ids per prompt (EOS excluded), in order. `stop_at_eos=False` always makes max_tokens."""
        if max_tokens < 1:
            raise ValueError(f"max_tokens must be >= 1, got {max_tokens}")
        if temperature < 0:
            raise ValueError(f"temperature must be >= 0, got {temperature}")
        prompts = [self._fit(list(p), max_tokens, i) for i, p in enumerate(prompt_ids)]
        order = sorted(range(len(prompts)), key=lambda i: len(prompts[i]))  # similar lengths share a chunk
        outs: list[list[int]] = [[] for _ in prompts]
        timing = {"prefill_s": 0.0, "decode_s": 0.0, "prefill_cpu_s": 0.0, "decode_cpu_s": 0.0, "prompt_tokens": 0,
                  "new_tokens": 0, "calls": 0}
        with self._lock:
            for start in range(0, len(order), self.max_batch):
                chunk = order[start : start + self.max_batch]
                for i, out in zip(chunk, self._run([prompts[i] for i in chunk], max_tokens, temperature, seed,
                                                   stop_at_eos, timing), strict=True):
                    outs[i] = out
            self.last_timing = timing
        return outs

    def _fit(self, ids: list[int], max_tokens: int, index: int) -> list[int]:
        room = self.config.context_length - max_tokens
        if room < 1:
            raise ValueError(f"max_tokens {max_tokens} leaves no room for a prompt in the model's context of "
                             f"{self.config.context_length} tokens ({self.path})")
        if not ids:
            raise ValueError(f"prompt {index} has no tokens")
        if len(ids) > room:
            if self.truncate == "error":
                raise ValueError(
                    f"prompt {index} has {len(ids)} tokens: with max_tokens {max_tokens} it exceeds the model's "
                    f"context of {self.config.context_length} tokens (shorten it, lower max_tokens, or make the "
                    f"backend with truncate='left')")
            ids = ids[-room:]
        return ids

    def _run(self, prompts: list[list[int]], max_tokens: int, temperature: float, seed: int, stop_at_eos: bool,
             timing: dict) -> list[list[int]]:
        n = len(prompts)
        rows = bucket(n, maximum=self.max_batch)
        C = shared_prefix(prompts, self.min_shared_prefix)  # run once, shared by the rows
        prefix = np.asarray(prompts[0][:C], np.int32) if C else None
        lengths = np.array([len(p) for p in prompts] + [len(prompts[0])] * (rows - n), np.int32)
        own = [p[C:] for p in prompts]
        P = bucket(max(len(p) for p in own), _MIN_PROMPT_BUCKET)
        M = bucket(max_tokens, _MIN_TOKENS_BUCKET, fine=False)  # max_tokens is traced: coarse is cheap
        own = own + [own[0]] * (rows - n)  # filler rows copy row 0, so they end when it does
        tokens = np.zeros((rows, P), np.int32)
        for r, p in enumerate(own):
            tokens[r, P - len(p) :] = p
        start = P - (lengths - C)
        slots = np.arange(P)[None]
        positions = (C + np.maximum(slots - start[:, None], 0)).astype(np.int32)
        valid = slots >= start[:, None]

        t0, c0 = time.perf_counter(), time.process_time()
        kv = _prefill(self._params, tokens[:, :-1], positions[:, :-1], valid[:, :-1],
                      None if prefix is None else jnp.asarray(prefix), cfg=self.config, cache_len=C + P + M)
        jax.block_until_ready(kv)
        t1, c1 = time.perf_counter(), time.process_time()
        cache = {**kv, "start": jnp.asarray(C + start), "prefix": jnp.int32(C), "last": jnp.asarray(tokens[:, -1]),
                 "length": jnp.asarray(lengths)}
        eos = self.tokenizer.eos_id if stop_at_eos else -1
        out = _decode(self._params, cache, jnp.int32(max_tokens if stop_at_eos else M), jnp.float32(temperature),
                      jax.random.PRNGKey(seed), cfg=self.config, prompt_len=C + P, max_len=M,
                      sampling=temperature > 0, eos_id=eos, bos_id=self.tokenizer.im_start)
        out = np.asarray(out)
        t2, c2 = time.perf_counter(), time.process_time()

        results = []
        for row in out[:n]:
            row = row[:max_tokens]
            if stop_at_eos:
                ends = np.flatnonzero((row == self.tokenizer.eos_id) | (row == decoding.PAD_ID))
                row = row[: ends[0]] if ends.size else row
            results.append(row.tolist())
        timing["prefill_s"] += t1 - t0
        timing["decode_s"] += t2 - t1
        timing["prefill_cpu_s"] += c1 - c0
        timing["decode_cpu_s"] += c2 - c1
        timing["prompt_tokens"] += int(lengths[:n].sum())
        timing["shared_prefix_tokens"] = timing.get("shared_prefix_tokens", 0) + C
        timing["new_tokens"] += sum(len(r) for r in results)
        timing["calls"] += 1
        return results

    def close(self) -> None:
        self._params = None
