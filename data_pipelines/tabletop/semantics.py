"""Meaning of requests, questions and answers over a scene, independent of their wording.

A `Description` picks objects: attribute filters (category, colour, size, image region, side of a
landmark, between two landmarks, pointed at) and at most one selector (ordinal position, closest to a
landmark). Questions are yes/no ("is it <description>?") or open ("which colour is it?"). The
annotator and the simulated user both answer and update the candidate set with these functions, so
the text layer (`language`) is the only place they can disagree.

Context-dependent parts (ordinals, "closest to") are evaluated within the current candidate set:
the objects still consistent with the request and every answer so far.
"""

from __future__ import annotations

import dataclasses
import math

from data_pipelines.dialogue_meta import answer_kind  # noqa: F401 (re-exported: the world writes that meta)
from data_pipelines.tabletop import vocab
from data_pipelines.tabletop.scene import Scene

SIMPLE_ATTRS: tuple[str, ...] = ("category", "colour", "size", "hpos", "vpos")
OPEN_ATTRS: tuple[str, ...] = (*SIMPLE_ATTRS, "order")

BETWEEN_T = (0.15, 0.85)  # projection onto the landmark segment
BETWEEN_DIST = 0.35  # max distance from the segment, in units of its length


@dataclasses.dataclass(frozen=True)
class Description:
    category: str | None = None
    afford: str | None = None
    colour: str | None = None
    size: str | None = None
    hpos: str | None = None
    vpos: str | None = None
    side: tuple[str, int] | None = None  # ('left' | 'right', landmark index): left/right of it
    between: tuple[int, int] | None = None  # landmark indices
    gesture: bool = False  # inside the pointing cone
    order: tuple[int, str] | None = None  # selector: k-th (1-based) from 'left' | 'right'
    near: int | None = None  # selector: the one closest to this landmark

    def replace(self, **kw) -> Description:
        return dataclasses.replace(self, **kw)

    def is_empty(self) -> bool:
        return self == Description()

    def to_json(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()
                if v is not None and v is not False}

    @classmethod
    def from_json(cls, d: dict) -> Description:
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})


@dataclasses.dataclass(frozen=True)
class Question:
    kind: str  # 'yn' | 'open'
    desc: Description = Description()  # yn: the proposition; open: the noun phrase it mentions
    attr: str | None = None  # open: which attribute is asked (OPEN_ATTRS)
    direction: str | None = None  # open 'order': counting from 'left' | 'right'
    options: tuple = ()  # alternatives offered ("red or blue?"), rendering and parsing only

    @property
    def topic(self) -> str:
        """The attribute a question is about (the annotator never asks one twice)."""
        if self.kind == "open":
            return self.attr
        d = self.desc
        if d.order is not None:
            return "order"
        if d.near is not None:
            return "near"
        if d.between is not None:
            return "between"
        if d.side is not None:
            return "side"
        for a in reversed(SIMPLE_ATTRS):  # the last-mentioned simple attribute is the asked one
            if getattr(d, a) is not None:
                return a
        return "none"

    def to_json(self) -> dict:
        return {"kind": self.kind, "desc": self.desc.to_json(), "attr": self.attr, "direction": self.direction,
                "options": list(self.options)}

    @classmethod
    def from_json(cls, d: dict) -> Question:
        return cls(d["kind"], Description.from_json(d.get("desc") or {}), d.get("attr"), d.get("direction"),
                   tuple(d.get("options") or ()))


@dataclasses.dataclass(frozen=True)
class Answer:
    polarity: str | None  # 'yes' | 'no' | None (open answer)
    attr: str | None = None  # open: the attribute answered; 'no': the corrected attribute, if any
    value: str | int | None = None

    def to_json(self) -> dict:
        return {"polarity": self.polarity, "attr": self.attr, "value": self.value}


# -- geometry ------------------------------------------------------------------------------------


def _dist(scene: Scene, i: int, j: int) -> float:
    (ax, ay), (bx, by) = scene.objects[i].center, scene.objects[j].center
    return math.hypot(ax - bx, ay - by)


def is_between(scene: Scene, i: int, a: int, b: int) -> bool:
    (px, py), (ax, ay), (bx, by) = scene.objects[i].center, scene.objects[a].center, scene.objects[b].center
    vx, vy = bx - ax, by - ay
    L2 = vx * vx + vy * vy
    if L2 < 1e-6:
        return False
    t = ((px - ax) * vx + (py - ay) * vy) / L2
    d = abs((px - ax) * vy - (py - ay) * vx) / math.sqrt(L2)
    return BETWEEN_T[0] <= t <= BETWEEN_T[1] and d <= BETWEEN_DIST * math.sqrt(L2)


def is_side(scene: Scene, i: int, direction: str, lm: int) -> bool:
    cx = scene.objects[i].center[0]
    lb = scene.objects[lm].box
    return cx < lb[0] if direction == "left" else cx > lb[2]


def order_sorted(scene: Scene, idx: list[int], direction: str) -> list[int]:
    key = lambda i: (scene.objects[i].center[0], i)  # noqa: E731
    return sorted(idx, key=key, reverse=(direction == "right"))


def closest(scene: Scene, idx: list[int], lm: int) -> list[int]:
    pool = [i for i in idx if i != lm]
    return [min(pool, key=lambda i: (_dist(scene, i, lm), i))] if pool else []


# -- matching ------------------------------------------------------------------------------------


def filter_only(desc: Description) -> Description:
    return desc.replace(order=None, near=None)


def match(scene: Scene, desc: Description, within: list[int] | None = None) -> list[int]:
    """Objects (indices, in `within` order) the description picks."""
    idx = list(range(len(scene.objects))) if within is None else list(within)
    pointed = set(scene.pointed()) if desc.gesture else None
    out = []
    for i in idx:
        o = scene.objects[i]
        if desc.category is not None and o.category != desc.category:
            continue
        if desc.afford is not None and o.category not in vocab.AFFORDANCES[desc.afford]["categories"]:
            continue
        if desc.colour is not None and o.colour != desc.colour:
            continue
        if desc.size is not None and o.size != desc.size:
            continue
        if desc.hpos is not None and scene.hpos(i) != desc.hpos:
            continue
        if desc.vpos is not None and scene.vpos(i) != desc.vpos:
            continue
        if desc.side is not None and (i == desc.side[1] or not is_side(scene, i, *desc.side)):
            continue
        if desc.between is not None and (i in desc.between or not is_between(scene, i, *desc.between)):
            continue
        if pointed is not None and i not in pointed:
            continue
        out.append(i)
    if desc.order is not None:
        k, direction = desc.order
        s = order_sorted(scene, out, direction)
        out = [s[k - 1]] if 1 <= k <= len(s) else []
    if desc.near is not None:
        out = closest(scene, out, desc.near)
    return out


# -- answering -----------------------------------------------------------------------------------


def answer_question(scene: Scene, target: int, cands: list[int], q: Question, rng=None,
                    p_correct: float = 0.0) -> Answer:
    """The truthful answer about `target`; a 'no' may name the right value of the one wrong attribute."""
    if q.kind == "open":
        if q.attr == "order":
            ctx = match(scene, filter_only(q.desc), cands)
            if target not in ctx:
                ctx = list(cands) if target in cands else list(range(len(scene.objects)))
            return Answer(None, "order", order_sorted(scene, ctx, q.direction or "left").index(target) + 1)
        return Answer(None, q.attr, scene.attr(target, q.attr))
    if target in match(scene, q.desc, cands):
        return Answer("yes")
    wrong = [a for a in SIMPLE_ATTRS if getattr(q.desc, a) is not None and getattr(q.desc, a) != scene.attr(target, a)]
    if len(wrong) == 1 and rng is not None and p_correct > 0 and rng.random() < p_correct:
        return Answer("no", wrong[0], scene.attr(target, wrong[0]))
    return Answer("no")


def update(scene: Scene, cands: list[int], q: Question, a: Answer) -> list[int]:
    """Candidates still consistent after the answer (uses no knowledge of the target)."""
    if q.kind == "open":
        if a.attr == "order":
            ctx = match(scene, filter_only(q.desc), cands) or list(cands)
            s = order_sorted(scene, ctx, q.direction or "left")
            return [s[a.value - 1]] if 1 <= a.value <= len(s) else list(cands)
        return [i for i in cands if scene.attr(i, a.attr) == a.value]
    picked = match(scene, q.desc, cands)
    out = picked if a.polarity == "yes" else [i for i in cands if i not in picked]
    if a.attr is not None:
        out = [i for i in out if scene.attr(i, a.attr) == a.value]
    return out
