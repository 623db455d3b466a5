"""An image-capable LLM as the Questioner (the paper's GPT-4V / Gemini rows: an MLLM asks, this project's
Guesser grounds, its Oracle answers).

    q = LLMQuestioner(make("openai:gpt-4o@https://HOST/v1"), max_turns=3)
    questions = q.ask_batch(images, requests, turns)       # one clarifying question per game

It has the parts of `Agent` that `SelfPlayEngine` uses of its Questioner: `name`, `max_turns`,
`ask_batch(images, requests, turns, features=None)` and `image_features` (a no-op: the LLM reads the image
itself). The stop predictor must then come from a model (`SelfPlayEngine(questioner=LLMQuestioner(...),
guesser=agent, oracle=agent, stopper=agent)`), since an LLM has none. Images are sent as JPEG (or PNG),
their longer side capped at `max_side` pixels; each prompt is the image, the request and the dialogue so
far, and the reply is cut to its first question.
"""

from __future__ import annotations

import io
import re
from collections.abc import Sequence
from typing import Any

from sinvig_jax.llm.base import LLM, Message

SYSTEM = ("You are a robot helping a person pick one object in the image. The person's request may fit several "
          "objects. Ask ONE short clarifying question that best tells the candidates apart (colour, position, "
          "size, what is near it). Reply with the question only, in lowercase, without quotes.")

_PREFIX = re.compile(r"^\s*(?:robot|agent|assistant|question|q)\s*[:\-]\s*", re.IGNORECASE)


def _image_bytes(image: Any, max_side: int, fmt: str) -> bytes:
    from sinvig_jax.agent import prepare_image

    img = prepare_image(image).image.convert("RGB")
    scale = max_side / max(img.size)
    if scale < 1:
        img = img.resize((max(1, round(img.width * scale)), max(1, round(img.height * scale))))
    buf = io.BytesIO()
    img.save(buf, format=fmt, **({"quality": 90} if fmt == "JPEG" else {}))
    return buf.getvalue()


def question_prompt(image: bytes, request: str, turns: Sequence[tuple[str, str]]) -> list[Message]:
    """The chat messages for one game: system instruction, then the image, request and dialogue so far."""
    lines = [f'The person said: "{request}"']
    if turns:
        lines.append("The dialogue so far:")
        for q, a in turns:
            lines += [f"robot: {q}", f"person: {a}"]
    lines.append("Your next question:")
    parts = [{"type": "image", "image": image}, {"type": "text", "text": "\n".join(lines)}]
    return [{"role": "system", "content": SYSTEM}, {"role": "user", "content": parts}]


def clean_question(text: str) -> str:
    """The first question of a reply: first non-empty line, no speaker prefix or quotes, one line."""
    line = next((ln for ln in text.strip().splitlines() if ln.strip()), "")
    line = _PREFIX.sub("", line).strip().strip('"\'“”').strip()
    if "?" in line:
        line = line[: line.index("?") + 1]
    return " ".join(line.split()).lower()


class LLMQuestioner:
    """The Questioner role played by an image-capable LLM (see the module docstring)."""

    def __init__(self, llm: LLM, *, max_turns: int = 3, max_tokens: int = 48, temperature: float = 0.0,
                 seed: int = 0, max_side: int = 768, image_format: str = "JPEG", empty: str = "which one?"):
        if not llm.accepts_images:
            raise ValueError(f"the LLM Questioner needs an image-capable backend, {llm.name} takes text only")
        if image_format not in ("JPEG", "PNG"):
            raise ValueError(f"image_format must be JPEG or PNG, got {image_format!r}")
        self.llm, self.max_turns = llm, int(max_turns)
        self.max_tokens, self.temperature, self.seed = int(max_tokens), float(temperature), int(seed)
        self.max_side, self.image_format, self.empty = int(max_side), image_format, empty
        self.name = f"llm:{llm.name}"

    def image_features(self, images: Sequence[Any]) -> _NoFeatures:
        return _NoFeatures()

    def prompts(self, images: Sequence[Any], requests: Sequence[str],
                turns: Sequence[Sequence[tuple[str, str]]]) -> list[list[Message]]:
        if not len(images) == len(requests) == len(turns):
            raise ValueError(f"{len(images)} images, {len(requests)} requests and {len(turns)} dialogues")
        return [question_prompt(_image_bytes(im, self.max_side, self.image_format), r, t)
                for im, r, t in zip(images, requests, turns, strict=True)]

    def ask_batch(self, images: Sequence[Any], requests: Sequence[str], turns: Sequence[Sequence[tuple[str, str]]],
                  *, features: Any = None) -> list[str]:
        """One clarifying question per game (`features` is accepted for the engine and ignored)."""
        texts = self.llm.complete(self.prompts(images, requests, turns), max_tokens=self.max_tokens,
                                  temperature=self.temperature, seed=self.seed)
        return [clean_question(t) or self.empty for t in texts]

    def ask(self, image: Any, request: str, turns: Sequence[tuple[str, str]] = ()) -> str:
        return self.ask_batch([image], [request], [turns])[0]


class _NoFeatures:
    """Stands in for `ImageFeatures`: the engine takes rows of it, the LLM never reads it."""

    def take(self, rows) -> _NoFeatures:
        return self
