"""The tabletop world's own parts of the evaluation: its scripted users and its metadata's breakdowns.

`sinvig_jax.evaluate` reaches this module by the world's name (records' `meta["world"] == "tabletop"`,
`sinvig_jax.evaluators.worlds`), so the generic evaluators never import the world:

* games (`ivg_user`, `hri`): `scripted_users` (one `SimulatedUser` per style and record, seeded per game
  by `default_rng([seed, style index, record index])`), `user_entry` (what a game's log says about its
  user), the styles, the held-out style and the HRI subsets;
* MT-VG (`grounding.summarize_boxes`): `clue_breakdown`, the success rate split by what the scene and
  dialogue asked of the Guesser, and `wrong_objects`, what the boxes on a wrong object are on and which
  kind of turn (a "yes", a "no", an open answer) ruled that object out.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from data_pipelines.dialogue_meta import answer_kind
from data_pipelines.tabletop.config import HRI_SUBSETS
from data_pipelines.tabletop.vocab import DONT_UNDERSTAND, HELDOUT_STYLE, STYLES, TRAIN_STYLES

NAME = "tabletop"
__all__ = ["HELDOUT_STYLE", "HRI_SUBSETS", "NAME", "STYLES", "clue_breakdown", "deciding_clue", "excluding_turn",
           "held_out", "pool_users", "scripted_users", "tabletop_metas", "user_entry", "wrong_objects"]


# -- games with the scripted user -------------------------------------------------------------------


def scripted_users(records: Sequence[Any], styles: Sequence[str | None], seed: int) -> list[Any]:
    """One SimulatedUser per (style, record), style-major; None = the record's own style. Raises
    SectionUnavailable when a record has no scene graph to answer from."""
    from data_pipelines.tabletop.user import SimulatedUser
    from sinvig_jax.evaluators import SectionUnavailable

    missing = [r.name for r in records if not (isinstance(r.meta, dict) and r.meta.get("scene"))]
    if missing:
        raise SectionUnavailable(f"the scripted user needs tabletop records with a scene graph in meta; "
                                 f"{len(missing)} of {len(records)} have none (e.g. {missing[0]})")
    users = []
    for s in styles:
        k = STYLES.index(s) + 1 if s else 0
        users += [SimulatedUser.from_record(r, rng=np.random.default_rng([seed, k, i]), style=s)
                  for i, r in enumerate(records)]
    return users


def pool_users(records: Sequence[Any], targets: Sequence[int], keys: Sequence[int], seed: int) -> list[Any]:
    """One SimulatedUser per self-play game on an unlabeled pool record (`records[i]`'s object
    `targets[i]`): it states its own request and answers truthfully, in a training style drawn per game
    (the held-out style stays held out). Seeded by `default_rng([seed, keys[i], targets[i]])`, `keys` being
    the games' stable pool indices, so a game's user does not depend on the chunking. Raises
    SectionUnavailable when a record has no scene graph."""
    from data_pipelines.tabletop.scene import scene_from_meta
    from data_pipelines.tabletop.user import SimulatedUser
    from sinvig_jax.evaluators import SectionUnavailable

    users = []
    for r, t, key in zip(records, targets, keys, strict=True):
        if not (isinstance(r.meta, dict) and r.meta.get("scene")):
            raise SectionUnavailable(f"the scripted user needs tabletop records with a scene graph in meta; "
                                     f"pool record {r.name} has none")
        rng = np.random.default_rng([int(seed), int(key), int(t)])
        style = TRAIN_STYLES[int(rng.integers(len(TRAIN_STYLES)))]
        users.append(SimulatedUser(scene_from_meta(r.meta), int(t), style, rng))
    return users


def user_entry(user: Any) -> dict[str, Any]:
    """A game's log fields about its scripted user."""
    return {"user_resolved": bool(user.resolved),  # the answers given leave only the target
            "not_understood": sum(a == DONT_UNDERSTAND for _, a in user.history)}


# -- MT-VG by the world's metadata ------------------------------------------------------------------


def tabletop_metas(records: Sequence[Any]) -> list[dict[str, Any]] | None:
    """The records' tabletop meta (with the request's candidates and the dialogue's remaining sets), or
    None unless every record has it."""
    metas = [r.meta for r in records]
    if not metas or not all(isinstance(m, dict) and m.get("world") == NAME and "candidates0" in m
                            and "dialogue" in m for m in metas):
        return None
    return metas


def wrong_objects(objects: np.ndarray, records: Sequence[Any]) -> dict[str, Any] | None:
    """What the Guesser picked where its box is on an object other than the target (`objects`: the
    `hit_objects` of its boxes; tabletop records, None for others): the share of those objects that
    the initial request fits (`candidates0`: the request read right, the dialogue not used) and the
    share of the target's category (`labels`). A Guesser that reads the request but not the answers
    has request_candidate 1.0."""
    if tabletop_metas(records) is None:
        return None
    wrong = [(r, int(o)) for r, o in zip(records, objects, strict=True) if o >= 0 and o != r.target]
    if not wrong:
        return {"n": 0, "request_candidate": None, "same_category": None, "excluded_by": None}
    # Of the wrong picks the request fits, the kind of turn that ruled each out (`n` of them, and
    # their share), against how the candidates the answers rule out are ruled out over all the
    # records: a kind that rules out more of the picks than of the candidates is one the Guesser
    # does not follow.
    picked = [excluding_turn(r.meta, o) for r, o in wrong if o in r.meta["candidates0"]]
    base = [excluding_turn(r.meta, o) for r in records for o in r.meta["candidates0"] if o != r.target]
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


def clue_breakdown(hit: np.ndarray, on_object: np.ndarray, records: Sequence[Any]) -> dict[str, Any] | None:
    """Success split by the tabletop metadata (None for other records): by the number of objects
    the initial request fits (`candidates0`: 1 = the request alone decides), by the request's mode
    (attribute description, gesture, ordinal selector, affordance), by `deciding_clue` and by
    `held_out`. Each group: n, success rate, and the share of boxes on some object that are on the
    target."""
    metas = tabletop_metas(records)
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
