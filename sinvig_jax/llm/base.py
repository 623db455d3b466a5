"""The one interface every LLM backend implements.

    llm = sinvig_jax.llm.make("local")                    # offline SmolLM2 in JAX
    llm = sinvig_jax.llm.make("openai:MODEL@http://127.0.0.1:8080/v1")
    llm = sinvig_jax.llm.cached(llm, "OUT/llm_cache")     # a resumed run asks nothing twice
    texts = llm.complete(prompts, max_tokens=256, temperature=0.0, seed=0)

A prompt is a list of chat messages `{"role": "system" | "user" | "assistant", "content": str}` (a bare str
is one user message); a message's content may also be a list of OpenAI-style parts, text and
`{"type": "image", "image": <PNG/JPEG bytes>}`, for backends whose `accepts_images` is True. `complete`
returns one completion per prompt, in order, without the prompt. The same (prompt, max_tokens,
temperature, seed) gives the same text on every call of a deterministic backend.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from typing import Any

Message = dict[str, Any]
Prompt = str | Sequence[Message]


class LLMError(RuntimeError):
    """A backend that cannot answer (server down, bad key, refusal, malformed reply); says which."""


def as_messages(prompt: Prompt) -> list[Message]:
    """The chat messages of a prompt (a bare str is one user message); checks their shape."""
    if isinstance(prompt, str):
        return [{"role": "user", "content": prompt}]
    msgs = [dict(m) for m in prompt]
    if not msgs:
        raise ValueError("an empty prompt (no messages)")
    for m in msgs:
        if m.get("role") not in ("system", "user", "assistant") or "content" not in m:
            raise ValueError(f"a prompt message needs a role (system/user/assistant) and content, got {m!r}")
    return msgs


class LLM(abc.ABC):
    """A batched text completer."""

    #: stable identity of backend + model (the completion cache's key includes it)
    name: str = "llm"
    accepts_images: bool = False

    @abc.abstractmethod
    def complete(self, prompts: Sequence[Prompt], *, max_tokens: int = 256, temperature: float = 0.0,
                 seed: int = 0) -> list[str]:
        """One completion per prompt, in order."""

    def close(self) -> None:  # noqa: B027 (optional hook)
        """Releases connections or device memory; the default has none."""
