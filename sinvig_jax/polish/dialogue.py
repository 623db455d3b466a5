"""Dialogues as text for the LLM, parsed back, and checked for keeping their meaning.

    text = format_dialogue(request, turns)     # "human: give me the cup\\nagent: is it red?\\nhuman: yes."
    request, turns = parse_dialogue(completion, num_turns=len(turns))   # raises Rejected(reason)
    check_meaning(turns, new_turns)            # raises Rejected("meaning:polarity", ...) etc.

`Rejected.kind` is a short category (`parse:lines`, `meaning:colour`, `unchanged`, ...) that the polishing counts sum
over; its message says what exactly went wrong, for the readable log.

The meaning check is lexical and deliberately strict: per turn, the answer's polarity (yes / no / open)
must be the same, and the colour, side and ordinal words of the question and of the answer must be the
same sets. Wording may change freely otherwise. It does not know the scene; the Guesser check that
follows it (`sinvig_jax.polish.run`) does.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from sinvig_jax.answer_words import COLOURS, ORDINALS, SIDES, answer_fits, attributes, polarity, words  # noqa: F401

MAX_UTTERANCE_CHARS = 240

_SPEAKERS = {"human": "human", "person": "human", "user": "human", "agent": "agent", "robot": "agent",
             "assistant": "agent"}
_LINE = re.compile(r"^\s*(?:[-*>\d.)\s]*)?\**\s*(human|person|user|agent|robot|assistant)\s*\**\s*:\s*\**\s*(.*)$",
                   re.IGNORECASE)
SPEAKER_TAG = re.compile(r"^\s*\**\s*(?:human|person|user|agent|robot|assistant)\s*\**\s*:\s*(.*)$", re.IGNORECASE)
_BULLET = re.compile(r"^\s*(?:[-*\u2022]|\d+[.)])\s+(.*\S)\s*$")



class Rejected(ValueError):
    """A polished utterance or dialogue that must not be trained on; `kind` is its category."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


def format_dialogue(request: str, turns: Sequence[tuple[str, str]]) -> str:
    lines = [f"human: {request}"]
    for q, a in turns:
        lines += [f"agent: {q}", f"human: {a}"]
    return "\n".join(lines)


def parse_bullets(text: str, max_items: int = 10) -> list[str]:
    """The items of a '- ...' / '1. ...' list in `text` (other lines ignored), at most `max_items`."""
    out = []
    for line in text.splitlines():
        m = _BULLET.match(line)
        if m and m.group(1).strip():
            out.append(m.group(1).strip()[:MAX_UTTERANCE_CHARS])
        if len(out) >= max_items:
            break
    return out


def parse_dialogue(text: str, num_turns: int) -> tuple[str, list[tuple[str, str]]]:
    """(request, turns) read from an LLM's rewrite with the same number of turns as the original.

    Lines without a speaker are skipped before the first utterance (a preamble) and end the dialogue
    after it; a dialogue that is complete ignores what follows. Speakers must alternate human, agent,
    human, ... starting with the human's request.
    """
    want = 2 * num_turns + 1
    utterances: list[str] = []
    for line in text.splitlines():
        m = _LINE.match(line)
        if not m:
            if utterances and line.strip():
                break
            continue
        speaker, said = _SPEAKERS[m.group(1).lower()], m.group(2).strip().strip('"').strip()
        expected = "human" if len(utterances) % 2 == 0 else "agent"
        if speaker != expected:
            raise Rejected("parse:speakers", f"line {len(utterances) + 1} is the {speaker}'s, not the {expected}'s")
        if not said:
            raise Rejected("parse:empty", f"line {len(utterances) + 1} ({speaker}) is empty")
        if len(said) > MAX_UTTERANCE_CHARS:
            raise Rejected("parse:overlong", f"line {len(utterances) + 1} has {len(said)} characters "
                                             f"(at most {MAX_UTTERANCE_CHARS})")
        utterances.append(said.lower())
        if len(utterances) == want:
            break
    if len(utterances) < want:
        raise Rejected("parse:lines", f"{len(utterances)} dialogue lines, expected {want}")
    request = utterances[0]
    turns = [(utterances[1 + 2 * k], utterances[2 + 2 * k]) for k in range(num_turns)]
    return request, turns


def check_meaning(original: Sequence[tuple[str, str]], rewritten: Sequence[tuple[str, str]]) -> None:
    """Raises Rejected when a rewritten turn changes what its question asks or its answer says."""
    if len(original) != len(rewritten):
        raise Rejected("parse:lines", f"{len(rewritten)} turns, expected {len(original)}")
    for k, ((q0, a0), (q1, a1)) in enumerate(zip(original, rewritten, strict=True), 1):
        p0, p1 = polarity(a0), polarity(a1)
        if p0 != p1:
            raise Rejected("meaning:polarity", f"turn {k}: answer {a0!r} is {p0 or 'open'}, {a1!r} is {p1 or 'open'}")
        for who, t0, t1 in (("question", q0, q1), ("answer", a0, a1)):
            at0, at1 = attributes(t0), attributes(t1)
            for kind in ("colour", "side", "ordinal"):
                if at0[kind] != at1[kind]:
                    raise Rejected(f"meaning:{kind}", f"turn {k}: {who} {t0!r} says {sorted(at0[kind]) or 'none'}, "
                                                      f"{t1!r} says {sorted(at1[kind]) or 'none'}")
