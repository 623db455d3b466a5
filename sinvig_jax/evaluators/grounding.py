"""MT-VG (the Guesser on full ground-truth dialogues) and the grounding baselines, by the same code.

* `mt_vg`: the Guesser's box from the request and ALL ground-truth turns; success = IoU > 0.5.
* `no_dialogue`: the same Guesser given only the initial request (context = request, no turns).
* `random_box`: an object-sized random box: the (width, height) of a uniformly drawn object of the
  same scene (any of `Record.boxes`, not only the target), at a uniformly random position inside
  the image; record i uses `default_rng([seed, i])`, so it is reproducible and independent of which
  other records are evaluated (`max_examples`).
* `random_object`: one of the scene's annotated boxes, uniformly (what a Guesser that finds objects
  but understands nothing would score); also its expectation over the draw.
* `random_candidate` (tabletop records only): uniformly one of the objects the initial request fits
  (`meta.candidates0`): a Guesser that understood the request perfectly but asked nothing.

Each reports the success rate on all records and on the records whose dialogue has >= 1 turn (where
asking was needed), and the mean IoU. On tabletop records each also carries `by_clue` (see
`clue_breakdown`): the success rate split by what the scene and dialogue asked of the Guesser, and
`wrong_object` (see `wrong_objects`): what the boxes on a wrong object are on, and which kind of turn
(a "yes", a "no", an open answer) ruled that object out.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from data_pipelines.tabletop.semantics import answer_kind
from sinvig_jax import metrics
from sinvig_jax.evaluators.common import EvalData, Role, generate
from sinvig_jax.inference import box_tokens_to_pixels
from sinvig_jax.prompts import Task


def hit_objects(pred: np.ndarray, data: EvalData) -> np.ndarray:
    """[N] int: the index (in `Record.boxes`) of the object the box is on (its largest IoU, when
    > 0.5), -1 where it is on none."""
    out = []
    for p, r in zip(np.asarray(pred, np.float32), data.records, strict=True):
        iou = metrics.box_iou(p, np.asarray(r.boxes))
        out.append(int(iou.argmax()) if len(iou) and iou.max() > 0.5 else -1)
    return np.asarray(out, np.int64)


def tabletop_metas(data: EvalData) -> list[dict[str, Any]] | None:
    """The records' tabletop meta (with the request's candidates and the dialogue's remaining sets), or
    None unless every record has it."""
    metas = [r.meta for r in data.records]
    if not metas or not all(isinstance(m, dict) and m.get("world") == "tabletop" and "candidates0" in m
                            and "dialogue" in m for m in metas):
        return None
    return metas


def wrong_objects(objects: np.ndarray, data: EvalData) -> dict[str, Any] | None:
    """What the Guesser picked where its box is on an object other than the target (`objects`: the
    `hit_objects` of its boxes; tabletop records, None for others): the share of those objects that
    the initial request fits (`candidates0`: the request read right, the dialogue not used) and the
    share of the target's category (`labels`). A Guesser that reads the request but not the answers
    has request_candidate 1.0."""
    if tabletop_metas(data) is None:
        return None
    wrong = [(r, int(o)) for r, o in zip(data.records, objects, strict=True) if o >= 0 and o != r.target]
    if not wrong:
        return {"n": 0, "request_candidate": None, "same_category": None, "excluded_by": None}
    # Of the wrong picks the request fits, the kind of turn that ruled each out (`n` of them, and
    # their share), against how the candidates the answers rule out are ruled out over all the
    # records: a kind that rules out more of the picks than of the candidates is one the Guesser
    # does not follow.
    picked = [excluding_turn(r.meta, o) for r, o in wrong if o in r.meta["candidates0"]]
    base = [excluding_turn(r.meta, o) for r in data.records for o in r.meta["candidates0"] if o != r.target]
    kinds = sorted(set(base) | set(picked))
    return {"n": len(wrong),
            "request_candidate": float(np.mean([o in r.meta["candidates0"] for r, o in wrong])),
            "same_category": float(np.mean([r.labels[o] == r.labels[r.target] for r, o in wrong])),
            "excluded_by": {k: {"n": picked.count(k), "picks": picked.count(k) / len(picked) if picked else None,
                                "candidates": base.count(k) / len(base)} for k in kinds} if base else None}


def excluding_turn(meta: dict[str, Any], obj: int) -> str:
    """The kind of the first tabletop turn whose remaining set (`dialogue[i].after`) leaves out `obj`,
    a candidate of the request: 'yes' / 'no' (the answer to a yes/no question), 'open' (an answer
    naming a value: a colour, a position, ...), 'none' (no turn rules it out; a dialogue that ends
    with it still in), or 'unknown' (meta without the remaining sets)."""
    for turn in meta.get("dialogue", ()):
        if "after" not in turn:
            return "unknown"  # a world version without the remaining sets
        if obj not in turn["after"]:
            return answer_kind(turn)
    return "none"


def summarize_boxes(pred: np.ndarray, data: EvalData) -> dict[str, Any]:
    """Success rate (IoU > 0.5), mean IoU, and the same on records with >= 1 ground-truth turn.

    Also splits the errors into finding objects and choosing among them: `object_hit_rate`, the
    fraction of boxes on some annotated object (IoU > 0.5), and `target_given_object`, the fraction
    of those that are on the target; a Guesser that finds objects but ignores the words scores the
    scene's 1 / objects there (`chance_given_object`, the mean of 1 / len(boxes)). On tabletop
    records `wrong_object` says which other objects it picked (`wrong_objects`)."""
    iou = metrics.box_iou(pred, data.target_boxes())
    hit = iou > 0.5
    objects = hit_objects(pred, data)
    on_object = objects >= 0
    with_turns = np.asarray([len(r.turns) > 0 for r in data.records])
    sr, n = metrics.success_rate(hit)
    sr_t, n_t = metrics.success_rate(hit[with_turns])
    return {"success_rate": sr, "n": n, "mean_iou": float(iou.mean()),
            "success_rate_with_turns": sr_t, "n_with_turns": n_t,
            "mean_iou_with_turns": float(iou[with_turns].mean()) if n_t else None,
            "object_hit_rate": float(on_object.mean()) if n else None,
            "target_given_object": float(hit[on_object].mean()) if on_object.any() else None,
            "chance_given_object": float(np.mean([1.0 / len(r.boxes) for r in data.records])) if n else None,
            "by_clue": clue_breakdown(hit, on_object, data),
            "wrong_object": wrong_objects(objects, data),
            "_iou": iou}


def deciding_clue(meta: dict[str, Any]) -> str:
    """What singled the target out in a tabletop dialogue: 'request' when the initial request
    already fits one object, else the topic of the first turn that left one candidate ('colour',
    'order', 'near', 'size', 'hpos', 'vpos', 'side', 'category', 'between'), or 'unresolved'."""
    if len(meta["candidates0"]) == 1:
        return "request"
    for turn in meta["dialogue"]:
        if turn["n_after"] == 1:
            return str(turn["topic"])
    return "unresolved"


def held_out(meta: dict[str, Any]) -> str:
    """Which of the world's held-out parts a tabletop record uses (docs/TABLETOP.md): 'none', 'style'
    (the formal style, whose words train never has), 'combo' (the target is a held-out (colour,
    category) pair) or 'style+combo'."""
    parts = [name for name, key in (("style", "heldout_style"), ("combo", "heldout_combo")) if meta.get(key)]
    return "+".join(parts) or "none"


def clue_breakdown(hit: np.ndarray, on_object: np.ndarray, data: EvalData) -> dict[str, Any] | None:
    """Success split by the tabletop metadata (None for other records): by the number of objects
    the initial request fits (`candidates0`: 1 = the request alone decides), by the request's mode
    (attribute description, gesture, ordinal selector, affordance), by `deciding_clue` and by
    `held_out`. Each group: n, success rate, and the share of boxes on some object that are on the
    target."""
    metas = tabletop_metas(data)
    if metas is None:
        return None
    keys = {"initial_candidates": [str(n) if n < 4 else "4+" for n in (len(m["candidates0"]) for m in metas)],
            "request_mode": [str(m.get("mode", "?")) for m in metas],
            "deciding_clue": [deciding_clue(m) for m in metas],
            "held_out": [held_out(m) for m in metas]}
    out: dict[str, Any] = {}
    for name, labels in keys.items():
        labels = np.asarray(labels)
        groups = {}
        for g in sorted(set(labels.tolist())):
            sel = labels == g
            on = sel & on_object
            groups[g] = {"n": int(sel.sum()), "success_rate": float(hit[sel].mean()),
                         "target_given_object": float(hit[on].mean()) if on.any() else None}
        out[name] = groups
    return out


def guesser_boxes(role: Role, data: EvalData, *, dialogue: bool, beam_size: int, batch_size: int,
                  progress=None) -> np.ndarray:
    """[N, 4] pixel boxes of the Guesser with all turns (dialogue=True) or the request only."""
    enc = [role.encode(Task.GUESSER, request=r.request, turns=r.turns if dialogue else ())
           for r in data.records]
    tokens = generate(role, data.images(role.image_size), enc, np.arange(len(data)), kind="box",
                      beam_size=beam_size, max_len=None, batch_size=batch_size, progress=progress)
    return box_tokens_to_pixels(tokens, data.image_sizes())


def mt_vg(role: Role, data: EvalData, *, beam_size: int, batch_size: int, progress=None) -> dict[str, Any]:
    boxes = guesser_boxes(role, data, dialogue=True, beam_size=beam_size, batch_size=batch_size, progress=progress)
    out = summarize_boxes(boxes, data)
    out["role"] = role.describe()
    out["_boxes"] = boxes
    return out


def no_dialogue(role: Role, data: EvalData, *, beam_size: int, batch_size: int, progress=None) -> dict[str, Any]:
    boxes = guesser_boxes(role, data, dialogue=False, beam_size=beam_size, batch_size=batch_size,
                          progress=progress)
    out = summarize_boxes(boxes, data)
    out["role"] = role.describe()
    out["description"] = "the same Guesser, context = initial request only (no turns)"
    return out


def random_boxes(data: EvalData, seed: int) -> np.ndarray:
    """Object-sized random boxes (see the module docstring), reproducible per (seed, record index)."""
    out = np.zeros((len(data), 4), np.float32)
    for i, r in enumerate(data.records):
        rng = np.random.default_rng([seed, i])
        b = np.asarray(r.boxes, np.float64).reshape(-1, 4)
        j = rng.integers(len(b))
        w, h = b[j, 2:] - b[j, :2]
        w, h = min(w, r.width), min(h, r.height)
        x0, y0 = rng.uniform(0, r.width - w), rng.uniform(0, r.height - h)
        out[i] = [x0, y0, x0 + w, y0 + h]
    return out


def _pick_among(data: EvalData, seed: int, choices_of) -> tuple[np.ndarray, float]:
    """A uniform pick among each record's candidate boxes, and the expected success over the pick."""
    boxes, expected = np.zeros((len(data), 4), np.float32), []
    for i, r in enumerate(data.records):
        idx = choices_of(r)
        b = np.asarray(r.boxes, np.float32)[idx]
        rng = np.random.default_rng([seed, i])
        boxes[i] = b[rng.integers(len(b))]
        expected.append(float((metrics.box_iou(b, np.asarray(r.target_box)[None]) > 0.5).mean()))
    return boxes, float(np.mean(expected))


def baselines(role: Role | None, data: EvalData, *, beam_size: int, batch_size: int, seed: int,
              progress=None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if role is not None:
        out["no_dialogue"] = no_dialogue(role, data, beam_size=beam_size, batch_size=batch_size, progress=progress)
    rb = summarize_boxes(random_boxes(data, seed), data)
    rb["description"] = ("object-sized random box: (w, h) of a random object of the scene, position uniform "
                         f"inside the image; rng default_rng([{seed}, record index])")
    out["random_box"] = rb
    boxes, expected = _pick_among(data, seed, lambda r: np.arange(len(r.boxes)))
    ro = summarize_boxes(boxes, data)
    ro.update(expected_success_rate=expected, description="a uniformly random one of the scene's annotated boxes")
    out["random_object"] = ro
    if all(isinstance(r.meta, dict) and r.meta.get("candidates0") for r in data.records):
        boxes, expected = _pick_among(data, seed, lambda r: np.asarray(r.meta["candidates0"], np.int64))
        rc = summarize_boxes(boxes, data)
        rc.update(expected_success_rate=expected,
                  description="a uniformly random one of the objects the initial request fits (tabletop "
                              "meta.candidates0): understands the request, asks nothing")
        out["random_candidate"] = rc
    return out
