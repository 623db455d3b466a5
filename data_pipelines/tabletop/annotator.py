"""The scripted annotator: picks an (often ambiguous) initial request, then asks informative questions.

Every question splits the current candidates (both answers leave fewer objects), never repeats a
topic and never asks what the request or earlier answers already settled; spatial questions are only
asked when every candidate is clearly on one side of the boundary they use, so the answer is visible.
The dialogue ends when exactly one candidate (the target) is left.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

from data_pipelines.tabletop import language, vocab
from data_pipelines.tabletop.scene import Scene
from data_pipelines.tabletop.semantics import (
    SIMPLE_ATTRS,
    Answer,
    Description,
    Question,
    answer_question,
    closest,
    is_between,
    is_side,
    match,
    order_sorted,
    update,
)

TOPIC_WEIGHTS = {"category": 3.0, "colour": 3.0, "size": 2.0, "hpos": 1.2, "vpos": 0.8, "order": 1.5,
                 "near": 1.0, "between": 0.6, "side": 0.8}
NEAR_RATIO = 1.35  # the closest candidate must be this much closer than the next one


@dataclasses.dataclass
class Turn:
    question: Question
    answer: Answer
    q_text: str
    a_text: str
    before: list[int]
    after: list[int]

    def to_json(self) -> dict:
        return {"topic": self.question.topic, "question": self.question.to_json(), "answer": self.answer.to_json(),
                "n_before": len(self.before), "n_after": len(self.after),
                "after": [int(i) for i in self.after]}  # the objects still consistent after this answer


# -- clarity checks (pixels at 96 px, scaled) ---------------------------------------------------


def _unit(scene: Scene) -> float:
    return scene.width / 96


def clear_hpos(scene: Scene, idx) -> bool:
    return all(scene.hpos_margin(i) >= 3 * _unit(scene) for i in idx)


def clear_vpos(scene: Scene, idx) -> bool:
    return all(scene.vpos_margin(i) >= 3 * _unit(scene) for i in idx)


def clear_order(scene: Scene, idx) -> bool:
    xs = sorted(scene.objects[i].center[0] for i in idx)
    return all(b - a >= 8 * _unit(scene) for a, b in itertools.pairwise(xs))


def clear_near(scene: Scene, idx, lm: int) -> bool:
    pool = [i for i in idx if i != lm]
    if len(pool) < 2:
        return False
    (lx, ly) = scene.objects[lm].center
    d = sorted(np.hypot(scene.objects[i].center[0] - lx, scene.objects[i].center[1] - ly) for i in pool)
    return d[1] >= NEAR_RATIO * d[0]


def clear_side(scene: Scene, idx, direction: str, lm: int) -> bool:
    lb = scene.objects[lm].box
    edge = lb[0] if direction == "left" else lb[2]
    return all(abs(scene.objects[i].center[0] - edge) >= 3 * _unit(scene) for i in idx)


def landmarks(scene: Scene, exclude) -> list[int]:
    """Objects outside `exclude` that a short phrase names uniquely."""
    rng = np.random.default_rng(0)  # wording is irrelevant here, only whether a name exists
    return [i for i in range(len(scene.objects)) if i not in exclude and language.landmark_np(scene, i, rng)]


# -- questions -----------------------------------------------------------------------------------


def known_attrs(scene: Scene, cands: list[int]) -> dict:
    out = {}
    for a in ("category", "colour", "size"):
        vs = {scene.attr(i, a) for i in cands}
        if len(vs) == 1:
            out[a] = vs.pop()
    return out


def _values(scene: Scene, cands, attr) -> list:
    order = {"category": vocab.CATEGORY_NAMES, "colour": vocab.COLOUR_NAMES, "size": vocab.SIZES,
             "hpos": vocab.HPOS, "vpos": vocab.VPOS}[attr]
    present = {scene.attr(i, attr) for i in cands}
    return [v for v in order if v in present]


def candidate_questions(scene: Scene, target: int, cands: list[int], used: set[str],
                        rng: np.random.Generator) -> list[tuple[float, Question]]:
    """Informative questions about new topics, with sampling weights."""
    known = known_attrs(scene, cands)
    mention = Description(**{a: v for a, v in known.items() if a == "category" and rng.random() < 0.5})
    out: list[tuple[float, Question]] = []
    for attr in SIMPLE_ATTRS:
        if attr in used:
            continue
        values = _values(scene, cands, attr)
        if len(values) < 2:
            continue
        if (attr == "hpos" and not clear_hpos(scene, cands)) or (attr == "vpos" and not clear_vpos(scene, cands)):
            continue
        w = TOPIC_WEIGHTS[attr]
        ctx = mention.replace(**{attr: None})
        p_opts = {"category": 0.3, "colour": 0.3, "size": 0.6, "hpos": 0.5, "vpos": 1.0}[attr]
        if rng.random() < 0.5:
            opts = tuple(values) if rng.random() < p_opts else ()
            out.append((w, Question("open", ctx, attr, options=opts)))
        else:
            tv = scene.attr(target, attr)
            v = tv if rng.random() < 0.5 else values[int(rng.integers(len(values)))]
            out.append((w, Question("yn", ctx.replace(**{attr: v}))))
    if "order" not in used and 2 <= len(cands) <= 5 and clear_order(scene, cands):
        direction = "left" if rng.random() < 0.6 else "right"
        if rng.random() < 0.5:
            out.append((TOPIC_WEIGHTS["order"], Question("open", mention, "order", direction=direction)))
        else:
            ranked = order_sorted(scene, cands, direction)
            k = ranked.index(target) + 1 if rng.random() < 0.5 else int(rng.integers(1, min(len(ranked), 3) + 1))
            if k <= len(vocab.ORDINALS):
                out.append((TOPIC_WEIGHTS["order"], Question("yn", mention.replace(order=(k, direction)))))
    lms = None
    if {"near", "between", "side"} - used:
        lms = landmarks(scene, cands)
    if "near" not in used and lms:
        ok = [lm for lm in lms if clear_near(scene, cands, lm)]
        if ok:
            lm = ok[int(rng.integers(len(ok)))]
            out.append((TOPIC_WEIGHTS["near"], Question("yn", mention.replace(near=lm))))
    if "between" not in used and lms and len(lms) >= 2:
        pairs = [(a, b) for a, b in itertools.combinations(lms, 2)
                 if sum(is_between(scene, i, a, b) for i in cands) == 1]
        if pairs:
            a, b = pairs[int(rng.integers(len(pairs)))]
            out.append((TOPIC_WEIGHTS["between"], Question("yn", mention.replace(between=(a, b)))))
    if "side" not in used and lms:
        ok = []
        for lm in lms:
            for direction in ("left", "right"):
                n_in = sum(is_side(scene, i, direction, lm) for i in cands)
                if 0 < n_in < len(cands) and clear_side(scene, cands, direction, lm):
                    ok.append((direction, lm))
        if ok:
            side = ok[int(rng.integers(len(ok)))]
            out.append((TOPIC_WEIGHTS["side"], Question("yn", mention.replace(side=side))))
    return out


def script_dialogue(scene: Scene, target: int, cands: list[int], style: str, rng: np.random.Generator,
                    max_turns: int = 5, used: set[str] | None = None) -> list[Turn] | None:
    """Questions and answers until only the target is left; None if that is not reachable.

    `used`: topics already asked (a dialogue continued after earlier turns), never asked again."""
    turns: list[Turn] = []
    used = set(used or ())
    while len(cands) > 1:
        if len(turns) >= max_turns:
            return None
        options = candidate_questions(scene, target, cands, used, rng)
        if not options:
            return None
        w = np.array([o[0] for o in options])
        q = options[int(rng.choice(len(options), p=w / w.sum()))][1]
        a = answer_question(scene, target, cands, q, rng, language.P_CORRECT[style])
        after = update(scene, cands, q, a)
        assert target in after and len(after) < len(cands), (q, a, cands, after)
        q_text = language.render_question(scene, q, rng)
        a_text = language.render_answer(scene, q, a, style, rng)
        turns.append(Turn(q, a, q_text, a_text, list(cands), after))
        used.add(q.topic)
        cands = after
    return turns


# -- requests ------------------------------------------------------------------------------------

_ATTR_SUBSET_WEIGHTS = {("category",): 6.0, ("category", "size"): 1.0, ("category", "colour"): 1.5,
                        ("colour",): 0.6, ("category", "hpos"): 0.4, ("category", "vpos"): 0.3,
                        ("colour", "size"): 0.3, ("colour", "category", "size"): 0.5}


def choose_request(scene: Scene, target: int, rng: np.random.Generator, mode: str = "attr",
                   ambiguous: bool | None = True) -> Description | None:
    """A request description for the target. mode: attr | gesture | afford | selector.

    ambiguous=True asks for 2+ matching objects, False for exactly one, None for either.
    """
    o = scene.objects[target]
    if mode == "gesture":
        d = Description(gesture=True)
        r = rng.random()
        if r < 0.4:
            d = d.replace(category=o.category)
        elif r < 0.5:
            d = d.replace(colour=o.colour, category=o.category)
        return d if target in match(scene, d) else None
    if mode == "afford":
        aff = [a for a, s in vocab.AFFORDANCES.items() if o.category in s["categories"]]
        if not aff:
            return None
        d = Description(afford=aff[0])
        return d if _ok_ambiguity(match(scene, d), ambiguous) else None
    if mode == "selector":
        return _selector_request(scene, target, rng)
    options = []
    for keys, w in _ATTR_SUBSET_WEIGHTS.items():
        d = Description(**{k: scene.attr(target, k) for k in keys})
        m = match(scene, d)
        if ("hpos" in keys and not clear_hpos(scene, m)) or ("vpos" in keys and not clear_vpos(scene, m)):
            continue
        if _ok_ambiguity(m, ambiguous):
            options.append((w if ambiguous else w / len(keys) ** 2, d))
    if not options:
        return None
    w = np.array([x[0] for x in options])
    return options[int(rng.choice(len(options), p=w / w.sum()))][1]


def _ok_ambiguity(m: list[int], ambiguous: bool | None) -> bool:
    return len(m) >= 2 if ambiguous else (len(m) == 1 if ambiguous is not None else len(m) >= 1)


def _selector_request(scene: Scene, target: int, rng: np.random.Generator) -> Description | None:
    """'the second cup from the left', 'the cup near the bowl', 'the cup between ...', 'left of ...'."""
    o = scene.objects[target]
    base = Description(category=o.category)
    D = match(scene, base)
    if len(D) < 2:
        return None
    lms = landmarks(scene, D)
    options: list[Description] = []
    if clear_order(scene, D) and len(D) <= 5:
        for direction in ("left", "right"):
            k = order_sorted(scene, D, direction).index(target) + 1
            if k <= 3:
                options.append(base.replace(order=(k, direction)))
    for lm in lms:
        if clear_near(scene, D, lm) and closest(scene, D, lm) == [target]:
            options.append(base.replace(near=lm))
        for direction in ("left", "right"):
            if is_side(scene, target, direction, lm) and clear_side(scene, D, direction, lm):
                options.append(base.replace(side=(direction, lm)))
    for a, b in itertools.combinations(lms, 2):
        if [i for i in D if is_between(scene, i, a, b)] == [target]:
            options.append(base.replace(between=(a, b)))
    if not options:
        return None
    return options[int(rng.integers(len(options)))]
