"""Reads a Llama GGUF file: hyperparameters, float32 weights in `llama.py`'s layout, the BPE tokenizer, ChatML.

    model = gguf_loader.load("model.gguf")
    model.config       # LlamaConfig from the `llama.*` metadata
    model.params       # numpy pytree, dequantized once (gguf.quants) and laid out for llama.py
    model.tokenizer    # GGUFTokenizer: encode / decode / render_chat (ChatML)
    model.identity     # "<file name>:<sha256 prefix>", part of the completion cache's key

Supported: architecture `llama` without RoPE scaling, tokenizer model `gpt2` (byte-level BPE) with the
`smollm` (digits split one by one, then GPT-2's byte-level pre-tokenizer) or plain GPT-2 pre-tokenizer, and
a ChatML chat template. Anything else is refused with an error that names the key, so a model is never run
with a half-understood layout.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import re
from collections.abc import Sequence
from typing import Any

import numpy as np

from sinvig_jax.llm.base import Message
from sinvig_jax.llm.llama import LlamaConfig

# gguf.constants.TokenType
_TOKEN_CONTROL, _TOKEN_USER_DEFINED = 3, 4
_PRE_TOKENIZERS = {"smollm": True, "gpt2": False, "gpt-2": False, "default": False}  # name -> digits split


def _field(reader, key: str, default: Any = None, *, path: str = "") -> Any:
    field = reader.fields.get(key)
    if field is None:
        if default is None:
            raise ValueError(f"GGUF metadata lacks {key} ({path})")
        return default
    return field.contents()


def file_identity(path: str) -> str:
    """`<file name>:<first 16 hex digits of its sha256>` (a stable model identity for cache keys)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            digest.update(block)
    return f"{os.path.basename(path)}:{digest.hexdigest()[:16]}"


def read_config(reader, path: str = "") -> LlamaConfig:
    """LlamaConfig from the `llama.*` keys (the architecture must be llama)."""
    arch = _field(reader, "general.architecture", path=path)
    if arch != "llama":
        raise ValueError(f"general.architecture is {arch!r}, only 'llama' is supported ({path})")
    scaling = _field(reader, "llama.rope.scaling.type", "none")
    if scaling not in ("none", ""):
        raise ValueError(f"llama.rope.scaling.type {scaling!r} is not supported ({path})")
    d_model = int(_field(reader, "llama.embedding_length", path=path))
    n_heads = int(_field(reader, "llama.attention.head_count", path=path))
    head_dim = int(_field(reader, "llama.attention.key_length", d_model // n_heads))
    rope_dims = int(_field(reader, "llama.rope.dimension_count", head_dim))
    if rope_dims != head_dim:
        raise ValueError(f"llama.rope.dimension_count {rope_dims} != head dim {head_dim}: partial RoPE is not "
                         f"supported ({path})")
    tokens = reader.fields.get("tokenizer.ggml.tokens")
    vocab = int(_field(reader, "llama.vocab_size", len(tokens.data) if tokens is not None else None, path=path))
    return LlamaConfig(
        vocab_size=vocab,
        d_model=d_model,
        n_layers=int(_field(reader, "llama.block_count", path=path)),
        n_heads=n_heads,
        n_kv_heads=int(_field(reader, "llama.attention.head_count_kv", n_heads)),
        head_dim=head_dim,
        ffn_dim=int(_field(reader, "llama.feed_forward_length", path=path)),
        rope_theta=float(_field(reader, "llama.rope.freq_base", 10000.0)),
        norm_eps=float(_field(reader, "llama.attention.layer_norm_rms_epsilon", path=path)),
        context_length=int(_field(reader, "llama.context_length", path=path)),
    )


def _half_split(w: np.ndarray, n_heads: int, head_dim: int) -> np.ndarray:
    """Rows [n_heads * head_dim, in] from GGUF's adjacent-pair RoPE order to half-split order per head."""
    order = np.concatenate([np.arange(0, head_dim, 2), np.arange(1, head_dim, 2)])
    return w.reshape(n_heads, head_dim, -1)[:, order].reshape(n_heads * head_dim, -1)


def read_params(reader, cfg: LlamaConfig, path: str = "", dtype=np.float32) -> dict[str, Any]:
    """Dequantized weights in llama.py's layout ([out, in] matrices, fused QKV and gate/up)."""
    import gguf

    tensors = {t.name: t for t in reader.tensors}
    used: set[str] = set()

    def get(name: str, shape: tuple[int, ...]) -> np.ndarray:
        if name not in tensors:
            raise ValueError(f"GGUF file lacks tensor {name} ({path})")
        used.add(name)
        t = tensors[name]
        a = gguf.quants.dequantize(t.data, t.tensor_type).astype(np.float32, copy=False)
        if a.shape != shape:
            raise ValueError(f"tensor {name} has shape {a.shape}, expected {shape} from the metadata ({path})")
        return a

    d, H, Hkv, D, F = cfg.d_model, cfg.n_heads, cfg.n_kv_heads, cfg.head_dim, cfg.ffn_dim
    layers = []
    for i in range(cfg.n_layers):
        p = f"blk.{i}."
        wq = _half_split(get(p + "attn_q.weight", (H * D, d)), H, D)
        wk = _half_split(get(p + "attn_k.weight", (Hkv * D, d)), Hkv, D)
        wv = get(p + "attn_v.weight", (Hkv * D, d))
        gate, up = get(p + "ffn_gate.weight", (F, d)), get(p + "ffn_up.weight", (F, d))
        layers.append({
            "attn_norm": get(p + "attn_norm.weight", (d,)).astype(dtype),
            "wqkv": np.concatenate([wq, wk, wv], axis=0).astype(dtype),
            "wo": get(p + "attn_output.weight", (d, H * D)).astype(dtype),
            "ffn_norm": get(p + "ffn_norm.weight", (d,)).astype(dtype),
            "w_gate_up": np.concatenate([gate, up], axis=0).astype(dtype),
            "w_down": get(p + "ffn_down.weight", (d, F)).astype(dtype),
        })
    params = {
        "embed": get("token_embd.weight", (cfg.vocab_size, d)).astype(dtype),
        "final_norm": get("output_norm.weight", (d,)).astype(dtype),
        "layers": layers,
        "output": None,
    }
    if "output.weight" in tensors:  # untied output projection
        params["output"] = get("output.weight", (cfg.vocab_size, d)).astype(dtype)
    unknown = sorted(set(tensors) - used)
    if unknown:
        raise ValueError(f"GGUF tensors {unknown[:5]} are not part of a plain Llama ({path})")
    return params


class GGUFTokenizer:
    """GPT-2-style byte-level BPE from a GGUF's tokens and merges (ids as llama.cpp gives them), and ChatML.

    Text is encoded without parsing special tokens: "<|im_end|>" typed by a user is plain text, never the
    control token. `render_chat` places the control tokens itself, encoding each text piece between them on
    its own, as llama.cpp does when it splits a prompt at its special tokens.
    """

    def __init__(self, tokens: Sequence[str], merges: Sequence[str], token_types: Sequence[int], *,
                 pre: str, eos_id: int, bos_id: int, chat_template: str, path: str = ""):
        from tokenizers import Tokenizer, decoders, models, pre_tokenizers

        if pre not in _PRE_TOKENIZERS:
            raise ValueError(f"tokenizer.ggml.pre {pre!r} is not supported (known: {sorted(_PRE_TOKENIZERS)}) "
                             f"({path})")
        self.tokens = list(tokens)
        self.vocab_size = len(self.tokens)
        vocab = {tok: i for i, tok in enumerate(self.tokens)}
        pairs = [tuple(m.split(" ")) for m in merges]
        bad = [m for m, p in zip(merges, pairs, strict=True) if len(p) != 2]
        if bad:
            raise ValueError(f"tokenizer.ggml.merges has malformed entries such as {bad[0]!r} ({path})")
        self._bpe = Tokenizer(models.BPE(vocab=vocab, merges=pairs))
        byte_level = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
        if _PRE_TOKENIZERS[pre]:
            self._bpe.pre_tokenizer = pre_tokenizers.Sequence(
                [pre_tokenizers.Digits(individual_digits=True), byte_level])
        else:
            self._bpe.pre_tokenizer = byte_level
        self._bpe.decoder = decoders.ByteLevel()
        self.control_ids = frozenset(i for i, t in enumerate(token_types) if t in (_TOKEN_CONTROL,))
        self.eos_id, self.bos_id = int(eos_id), int(bos_id)
        self.im_start, self.im_end = vocab.get("<|im_start|>"), vocab.get("<|im_end|>")
        if self.im_start is None or self.im_end is None or "<|im_start|>" not in (chat_template or "<|im_start|>"):
            raise ValueError(f"only ChatML models are supported: no <|im_start|>/<|im_end|> tokens or a "
                             f"different tokenizer.chat_template ({path})")
        found = re.search(r"<\|im_start\|>system\n(.*?)<\|im_end\|>", chat_template or "", re.DOTALL)
        #: what the template's first turn says when a prompt has no system message ("" = none)
        self.default_system = found.group(1) if found else ""

    def encode(self, text: str) -> list[int]:
        return self._bpe.encode(text, add_special_tokens=False).ids if text else []

    def encode_batch(self, texts: Sequence[str]) -> list[list[int]]:
        return [e.ids for e in self._bpe.encode_batch(list(texts), add_special_tokens=False)]

    def decode(self, ids: Sequence[int]) -> str:
        """Text of ids, control tokens (ChatML markers, end of text) dropped."""
        return self._bpe.decode([int(i) for i in ids if int(i) not in self.control_ids], skip_special_tokens=False)

    def render_chat(self, messages: Sequence[Message]) -> list[int]:
        """Token ids of a ChatML conversation ending in the assistant's turn header (the generation prompt).

        Follows SmolLM2's template: the default system turn when the first message is not a system one,
        then `<|im_start|>{role}\\n{content}<|im_end|>\\n` per message, then `<|im_start|>assistant\\n`.
        """
        ids: list[int] = []

        def turn(role: str, content: str) -> None:
            ids.extend([self.im_start, *self.encode(f"{role}\n{content}"), self.im_end, *self.encode("\n")])

        if self.default_system and messages and messages[0]["role"] != "system":
            turn("system", self.default_system)
        for m in messages:
            turn(m["role"], text_content(m))
        ids.extend([self.im_start, *self.encode("assistant\n")])
        return ids


def text_content(message: Message) -> str:
    """A message's text; content given as parts must be text parts only (this backend reads no images)."""
    content = message["content"]
    if isinstance(content, str):
        return content
    texts = []
    for part in content:
        if part.get("type") != "text":
            raise ValueError(f"the local backend reads text only, got a {part.get('type')!r} content part")
        texts.append(part["text"])
    return "".join(texts)


def read_tokenizer(reader, path: str = "") -> GGUFTokenizer:
    model = _field(reader, "tokenizer.ggml.model", path=path)
    if model != "gpt2":
        raise ValueError(f"tokenizer.ggml.model {model!r} is not supported, only byte-level BPE 'gpt2' ({path})")
    tokens = _field(reader, "tokenizer.ggml.tokens", path=path)
    return GGUFTokenizer(
        tokens,
        _field(reader, "tokenizer.ggml.merges", path=path),
        _field(reader, "tokenizer.ggml.token_type", [1] * len(tokens)),
        pre=_field(reader, "tokenizer.ggml.pre", "default"),
        eos_id=_field(reader, "tokenizer.ggml.eos_token_id", path=path),
        bos_id=_field(reader, "tokenizer.ggml.bos_token_id", path=path),
        chat_template=_field(reader, "tokenizer.chat_template", ""),
        path=path,
    )


@dataclasses.dataclass
class GGUFModel:
    config: LlamaConfig
    params: dict[str, Any]
    tokenizer: GGUFTokenizer
    identity: str
    path: str


def load(path: str, dtype=np.float32) -> GGUFModel:
    """Reads a Llama GGUF file (see the module docstring for what is supported)."""
    import gguf

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no GGUF model file at {path}")
    try:
        reader = gguf.GGUFReader(path)
    except (ValueError, OSError) as e:
        raise ValueError(f"not a readable GGUF file: {e} ({path})") from e
    cfg = read_config(reader, path)
    tokenizer = read_tokenizer(reader, path)
    if tokenizer.vocab_size != cfg.vocab_size:
        raise ValueError(f"{tokenizer.vocab_size} tokenizer tokens but llama.vocab_size {cfg.vocab_size} ({path})")
    params = read_params(reader, cfg, path, dtype)
    return GGUFModel(cfg, params, tokenizer, file_identity(path), path)
