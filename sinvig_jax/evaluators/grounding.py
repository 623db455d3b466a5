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
asking was needed), and the mean IoU. On the records of a world with evaluation parts of its own
(`worlds`: the tabletop world, `data_pipelines/tabletop/evaluators.py`) each also carries `by_clue`
(`clue_breakdown`): the success rate split by what the scene and dialogue asked of the Guesser, and
`wrong_object` (`wrong_objects`): what the boxes on a wrong object are on, and which kind of turn
(a "yes", a "no", an open answer) ruled that object out.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sinvig_jax import metrics
from sinvig_jax.evaluators import worlds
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


def wrong_objects(objects: np.ndarray, data: EvalData) -> dict[str, Any] | None:
    """What the Guesser picked where its box is on another object than the target (`objects`: the
    `hit_objects` of its boxes), by the records' world (`worlds`; the tabletop world's
    `wrong_objects`); None for records of no such world."""
    world = worlds.of_records(data.records)
    return world.wrong_objects(objects, data.records) if world is not None else None


def clue_breakdown(hit: np.ndarray, on_object: np.ndarray, data: EvalData) -> dict[str, Any] | None:
    """Success split by what the records' world says each record asked of the Guesser (the tabletop
    world's `clue_breakdown`: initial candidates, request mode, deciding clue, held-out parts); None
    for records of no such world."""
    world = worlds.of_records(data.records)
    return world.clue_breakdown(hit, on_object, data.records) if world is not None else None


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
