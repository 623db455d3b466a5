"""The annotated dialogue a record's `meta` may carry, read without the world that wrote it.

The tabletop world stores each turn's meaning in `meta["dialogue"][i]` (`Turn.to_json()`: the
question's kind and topic, the answer's polarity or value, the candidates left after it); the input
pipeline and the evaluators read it through these helpers, so they need not import the world.
"""

from __future__ import annotations


def answer_kind(turn: dict) -> str:
    """A meta dialogue turn's answer (`Turn.to_json()`, a record's `meta.dialogue[i]`): 'yes' / 'no' to
    a yes/no question (`question.kind` 'yn', `answer.polarity`), else 'open' (an answer naming a value)."""
    q, a = turn.get("question") or {}, turn.get("answer") or {}
    if q.get("kind") == "yn" and a.get("polarity") in ("yes", "no"):
        return str(a["polarity"])
    return "open"
