"""The tasks every model is trained on, their instructions and the prompt scaffolding text.

Pure Python, below both the tokenizer (which must tokenize the scaffolding well, so it adds
`template_sentences` to every corpus) and `sinvig_jax.prompts` (which builds the prompts from it).
"""

from __future__ import annotations

import enum


class Task(enum.StrEnum):
    QUESTIONER = "questioner"
    GUESSER = "guesser"
    ORACLE_ANSWER = "oracle_answer"
    ORACLE_REQUEST = "oracle_request"
    CAPTION = "caption"
    STOP = "stop"
    DETECTION = "detection"  # OFA's detection pre-training task: every object's label and box


INSTRUCTIONS = {
    Task.QUESTIONER: "be helpful, and ask for clarification if unsure.",
    Task.GUESSER: "be helpful, and output bounding box only.",
    Task.ORACLE_ANSWER: "be helpful, and answer questions.",
    Task.ORACLE_REQUEST: "be helpful, and answer questions.",
    Task.CAPTION: "what do you see?",
    Task.STOP: "is it clear?",
    Task.DETECTION: "what are the objects in the image?",
}
HUMAN, AGENT = "human", "agent"


def template_sentences(repeat: int = 20) -> list[str]:
    """Prompt scaffolding added to every tokenizer corpus, so headers are a few pieces, never <unk>."""
    lines = [f"#instruction: {i}" for i in INSTRUCTIONS.values()]
    lines += ['#context: "human: agent: "', "#region:", "human: yes agent: no", "yes", "no"]
    return lines * repeat
