"""Does the Guesser read the request, or recall the scene's target? Requests for other objects.

  python -m analysis.other_targets --checkpoint workdirs/tabletop_r0 [--splits train,val] [--max_records 300]

Each dialogue record of the tabletop world has one scene and one target, so on the scenes it trained
on a Guesser can score by recalling "this image -> that box" without reading the words. This probe
asks, on the first --max_records scenes of each split, for every object that a colour + category
phrase singles out ("the red cup"), one request each, rendered by the world's own language code in
the record's style, with no dialogue. Per split it reports:

  own_target    success on the requests for the record's own target
  other         success on the requests for the other objects of the same scenes
  recalled      of the requests for other objects, the share whose box lands on the record's target
                (what a Guesser that recalls the scene rather than reads the request would do)
  on_object     share of boxes on some object

On train, `other` far below `own_target` with a high `recalled` means memorised scenes; on val
(new scenes) the two should match. --out writes the numbers as JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

import numpy as np

from data_pipelines.tabletop import language
from data_pipelines.tabletop.scene import scene_from_meta
from data_pipelines.tabletop.semantics import Description, match
from sinvig_jax import metrics
from sinvig_jax.evaluators.common import EvalData, load_role
from sinvig_jax.evaluators.grounding import guesser_boxes, hit_objects


def other_target_records(data: EvalData, seed: int = 0) -> tuple[list, np.ndarray, np.ndarray]:
    """Per record, one request per object that its colour + category singles out.

    Returns (records, own [M] bool: the object is the record's target, source [M]: the record index).
    """
    out, own, source = [], [], []
    for i, r in enumerate(data.records):
        scene = scene_from_meta(r.meta)
        style = r.meta.get("style") or "polite"
        rng = np.random.default_rng([seed, i])
        for j, o in enumerate(scene.objects):
            d = Description(category=o.category, colour=o.colour)
            if match(scene, d) != [j]:
                continue
            text = language.render_request(scene, d, style, rng)
            out.append(dataclasses.replace(r, target=j, request=text, turns=[]))
            own.append(j == r.target)
            source.append(i)
    return out, np.asarray(own), np.asarray(source)


def probe(role, data: EvalData, *, batch_size: int) -> dict:
    recs, own, source = other_target_records(data)
    sub = EvalData(recs, split=data.split)
    boxes = guesser_boxes(role, sub, dialogue=False, beam_size=1, batch_size=batch_size)
    hit = metrics.box_iou(boxes, sub.target_boxes()) > 0.5
    objects = hit_objects(boxes, sub)
    orig = np.asarray([data.records[s].target for s in source])
    other = ~own
    return {"records": len(data), "requests": len(recs), "own_requests": int(own.sum()),
            "own_target": float(hit[own].mean()) if own.any() else None,
            "other": float(hit[other].mean()) if other.any() else None,
            "recalled": float((objects[other] == orig[other]).mean()) if other.any() else None,
            "on_object": float((objects >= 0).mean())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", default=None, help="dataset dir (default: the checkpoint config's data.dir)")
    p.add_argument("--splits", default="train,val")
    p.add_argument("--max_records", type=int, default=300)
    p.add_argument("--batch_size", type=int, default=64)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    role = load_role(a.checkpoint)
    data_dir = a.data or role.config.data.dir
    res = {}
    for split in a.splits.split(","):
        res[split] = probe(role, EvalData.load(data_dir, split, a.max_records), batch_size=a.batch_size)
    print(f"Guesser of {a.checkpoint} (step {role.step}), colour + category requests for every object they "
          "single out, no dialogue:\n")
    print("| split | scenes | requests (own target) | own target | other objects | other: on the scene's target "
          "| on some object |")
    print("|---|---|---|---|---|---|---|")
    pct = lambda x: "-" if x is None else f"{100 * x:.1f}"  # noqa: E731
    for split, r in res.items():
        print(f"| {split} | {r['records']} | {r['requests']} ({r['own_requests']}) | {pct(r['own_target'])} | "
              f"{pct(r['other'])} | {pct(r['recalled'])} | {pct(r['on_object'])} |")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
