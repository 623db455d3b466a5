"""The words of dialogue answers: yes / no polarity, colour, side and ordinal words, and whether an
answer takes one of the alternatives its question offers. Lexical, English, no scene: the polishing
filter's meaning check (`sinvig_jax.polish.dialogue`) and the self-play filter `selfplay --answers_fit`
read answers with these.

    polarity("nope, the blue one.")    # 'no'
    attributes("the one at the top.")  # {'colour': frozenset(), 'side': frozenset({'top'}), 'ordinal': ...}
    answer_fits("is it the cup near the top or the cup at the bottom?", "the one on the right.")  # False
"""

from __future__ import annotations

import re

_WORD = re.compile(r"[a-z]+(?:'[a-z]+)?")

COLOURS = frozenset("red orange yellow green blue purple violet pink white black grey gray brown beige "
                    "silver gold cyan magenta turquoise".split())
SIDES = frozenset("left right middle center centre front back top bottom".split())
ORDINALS = frozenset("first second third fourth fifth sixth last 1st 2nd 3rd 4th 5th".split())
_NO = frozenset("no nope nah negative incorrect wrong neither not nor".split())
_YES = frozenset("yes yeah yep yup affirmative correct indeed exactly sure".split())
_YES_PHRASES = ("that's it", "that's the one", "that one", "that is it", "this one")


def words(text: str) -> list[str]:
    return _WORD.findall(text.lower().replace("\u2019", "'"))


def polarity(answer: str) -> str | None:
    """'yes', 'no' or None (an open answer such as 'the red one')."""
    ws = words(answer)
    if any(w in _NO or w.endswith("n't") for w in ws):
        return "no"
    low = " ".join(ws)
    if any(w in _YES for w in ws) or any(p in low for p in _YES_PHRASES):
        return "yes"
    return None


def attributes(text: str) -> dict[str, frozenset[str]]:
    ws = set(words(text))
    return {"colour": frozenset((ws & COLOURS) - {"gray"} | ({"grey"} if "gray" in ws else set())),
            "side": frozenset(ws & SIDES) - {"centre"} | ({"center"} if "centre" in ws else frozenset()),
            "ordinal": frozenset(ws & ORDINALS)}


def answer_fits(question: str, answer: str) -> bool:
    """Whether an answer takes one of the alternatives its question offers: for "is it the cup near the
    top or the cup at the bottom?" its colour, side and ordinal words must be some of the question's
    ("the one at the top." fits, "the one on the right." does not); a question that offers no such
    alternatives ("... or ...?" without them) fits any answer. Needs no labels: the self-play filter
    against an Oracle that answers beside the question."""
    if " or " not in f" {' '.join(words(question))} ":
        return True
    offered, said = attributes(question), attributes(answer)
    kinds = [k for k in ("colour", "side", "ordinal") if offered[k]]
    return not kinds or (any(said[k] for k in kinds) and all(said[k] <= offered[k] for k in kinds))
