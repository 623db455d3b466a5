"""IVG, IVG with the scripted user, and the HRI bench: games played by the batched self-play engine.

Every game starts from the record's own initial request (so the model-Oracle and the scripted-user
games differ only in who answers; `--ivg_request oracle` lets the model's Oracle state it in ivg)
and is played by `sinvig_jax.selfplay_engine.SelfPlayEngine`: the stop predictor (the Questioner's
checkpoint) before each question, Questioner / answerer turns up to `max_turns`, then the Guesser's
box; success = IoU > 0.5 with the record's target.

* ivg: the model's own Oracle (given the target region) answers.
* ivg_user: the tabletop world's scripted user (`SimulatedUser.from_record`: the record's scene
  graph, target, request and style) answers; it says it does not understand questions outside its
  grammar. Needs tabletop records (scene graph in meta). The users, their styles and the HRI subsets
  are the world's own (`data_pipelines/tabletop/evaluators.py`, reached by name: `worlds`).
* hri: the `hri` split, every game once per simulated-user style (default all styles, incl. the
  held-out 'formal'); the request is the record's fixed one, the style shapes the answers. Success per
  subset (meta.hri_subset) x style.

Simulated users are seeded per game: `default_rng([seed, style index, record index])`.
A per-game log (JSONL: request, each Q/A, stop probabilities, final and target box, IoU, success)
is written for every game evaluator.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

from sinvig_jax import metrics
from sinvig_jax.evaluators import SectionUnavailable, worlds  # SectionUnavailable: re-exported, its old home
from sinvig_jax.evaluators.common import EvalData, Role, RoleAssignment

_AGENTS: dict[tuple, Any] = {}


def agent_for(role: Role, settings) -> Any:
    """The `Agent` of a role with the evaluation's decoding options (one per checkpoint and options)."""
    from sinvig_jax.agent import Agent

    key = (id(role.variables), settings.beam(role), settings.max_len, settings.max_turns, settings.stop_threshold)
    if key not in _AGENTS:
        _AGENTS[key] = Agent(role.config, role.variables, role.tokenizer, beam_size=settings.beam(role),
                             stop_threshold=settings.stop_threshold, max_turns=settings.max_turns,
                             max_text_len=settings.max_len, max_batch=settings.batch_size, name=role.name)
    return _AGENTS[key]


def make_engine(roles: RoleAssignment, settings):
    try:
        from sinvig_jax.selfplay_engine import SelfPlayEngine
    except ImportError as e:  # the engine is its own module (issue 6)
        raise SectionUnavailable(f"the batched self-play engine is not importable: {e}") from e
    q = agent_for(roles.questioner, settings)
    return SelfPlayEngine(questioner=q, guesser=agent_for(roles.guesser, settings),
                          oracle=agent_for(roles.oracle, settings), stopper=q,
                          max_turns=settings.max_turns, stop_threshold=settings.stop_threshold)


def _users(data: EvalData, styles: list[str | None], seed: int) -> list[Any]:
    """One scripted user per (style, record), style-major; None = the record's own style (the records'
    world's `scripted_users`, `worlds.user_world`)."""
    return worlds.user_world(data.records).scripted_users(data.records, styles, seed)


def _log_entry(data: EvalData, i: int, res: Any, *, answerer: str, style: str | None, user=None) -> dict[str, Any]:
    r = data.records[i]
    entry = {
        "record": r.name, "image_id": r.image_id, "answerer": answerer,
        "style": style or (r.meta.get("style") if isinstance(r.meta, dict) else None),
        "subset": r.meta.get("hri_subset") if isinstance(r.meta, dict) else None,
        "request": res.request,
        "request_from": res.request_from,
        "dialogue": [{"q": q, "a": a} for q, a in res.turns],
        "stop_probs": [round(p, 3) for p in res.stop_probs],
        "stopped_by": res.stopped_by,
        "num_turns": res.num_turns,
        "final_box": [round(float(v), 1) for v in res.box],
        "target_box": [round(float(v), 1) for v in res.target_box],
        "iou": round(float(res.iou), 3),
        "success": bool(res.success),
        "ground_truth_dialogue": [{"q": q, "a": a} for q, a in r.turns],
    }
    if isinstance(r.meta, dict) and r.meta.get("candidates0") and res.request_from == "given":
        entry["initial_candidates"] = len(r.meta["candidates0"])  # objects the record's request fits
    if user is not None:
        entry.update(worlds.user_world(data.records).user_entry(user))
    return entry


def _mean(values) -> float | None:
    return float(np.mean(values)) if len(values) else None


def _summary(entries: list[dict[str, Any]]) -> dict[str, Any]:
    sr, n = metrics.success_rate([e["success"] for e in entries])
    out = {"n": n, "success_rate": sr, "mean_turns": _mean([e["num_turns"] for e in entries]),
           "mean_iou": _mean([e["iou"] for e in entries]),
           "stopped_by_predictor": _mean([e["stopped_by"] == "predictor" for e in entries])}
    stop = stop_vs_ambiguity(entries)
    if stop:
        out["stop_vs_ambiguity"] = stop
    if entries and "user_resolved" in entries[0]:
        out["user_resolved"] = float(np.mean([e["user_resolved"] for e in entries]))
        out["not_understood_per_game"] = float(np.mean([e["not_understood"] for e in entries]))
    return out


def stop_vs_ambiguity(entries: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Does the stop predictor know when to ask? Splits the games whose given request fits one object
    (nothing to ask: `initial_candidates` 1) from those it fits several, with the predictor's first
    p_yes and the share of games with >= 1 question in each (None without that metadata)."""
    games = [e for e in entries if "initial_candidates" in e and e["stop_probs"]]
    if not games:
        return None
    out = {}
    for name, sel in (("unambiguous", lambda e: e["initial_candidates"] == 1),
                      ("ambiguous", lambda e: e["initial_candidates"] > 1)):
        g = [e for e in games if sel(e)]
        out[name] = {"n": len(g), "first_p_yes": _mean([e["stop_probs"][0] for e in g]),
                     "asked": _mean([e["num_turns"] > 0 for e in g]),
                     "success_rate": _mean([e["success"] for e in g])}
    return out


def _write_log(path: str, entries: list[dict[str, Any]]) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w", encoding="utf-8") as f:
        for e in entries:
            f.write(json.dumps(e, ensure_ascii=False) + "\n")


def play(roles: RoleAssignment, data: EvalData, settings, *, answerer: str, styles: list[str | None] = (None,),
         oracle_request: bool = False, progress_factory=None) -> list[dict[str, Any]]:
    """Plays every record once per style (answerer 'oracle' or 'user'); returns per-game log entries.
    oracle_request: the model's Oracle states the initial request instead of the record's."""
    from sinvig_jax.selfplay_engine import GameSpec, answerer_from_users

    engine = make_engine(roles, settings)
    users = _users(data, list(styles), settings.seed) if answerer == "user" else None
    specs = [GameSpec(image=r.image, target_box=np.asarray(r.target_box, np.float32),
                      request=None if oracle_request else r.request,
                      image_id=r.image_id, target_index=int(r.target)) for r in data.records]
    specs = specs * len(styles)
    bar = (progress_factory or (lambda **kw: None))(total=len(specs), desc=f"games ({answerer})")
    results = engine.play(specs, answer_fn=answerer_from_users(users) if users else None)
    if bar is not None:
        bar.update(len(specs))
        bar.close()
    n = len(data)
    return [_log_entry(data, g % n, res, answerer=answerer, style=styles[g // n], user=users[g] if users else None)
            for g, res in enumerate(results)]


def _engine_settings(settings, roles: RoleAssignment) -> str:
    q = agent_for(roles.questioner, settings)
    return f"max {q.max_turns} questions, stop threshold {q.stop_threshold}, beam {q.beam_size}"


def evaluate(name: str, roles: RoleAssignment, data: EvalData, settings, *, log_path: str,
             progress_factory=None) -> dict[str, Any]:
    if name == "ivg":
        by_oracle = getattr(settings, "ivg_request", "dataset") == "oracle"
        entries = play(roles, data, settings, answerer="oracle", oracle_request=by_oracle,
                       progress_factory=progress_factory)
        desc = (f"model Oracle answers, {'Oracle-stated' if by_oracle else 'dataset'} requests, "
                f"{_engine_settings(settings, roles)}")
    elif name == "ivg_user":
        entries = play(roles, data, settings, answerer="user", progress_factory=progress_factory)
        desc = f"scripted tabletop user (record's style) answers, {_engine_settings(settings, roles)}"
    elif name == "hri":
        world = worlds.user_world(data.records)
        hri_subsets, all_styles = world.HRI_SUBSETS, world.STYLES
        subsets = {r.meta.get("hri_subset") if isinstance(r.meta, dict) else None for r in data.records}
        if not subsets <= set(hri_subsets):
            raise SectionUnavailable(f"the HRI bench needs the tabletop hri split (meta.hri_subset in "
                                     f"{hri_subsets}); got subsets {sorted(map(str, subsets))}")
        styles = list(settings.styles) or list(all_styles)
        bad = set(styles) - set(all_styles)
        if bad:
            raise ValueError(f"unknown user styles {sorted(bad)}; known: {all_styles}")
        entries = play(roles, data, settings, answerer="user", styles=styles, progress_factory=progress_factory)
        desc = (f"scripted users of styles {styles} (each game once per style; fixed record request), "
                f"{_engine_settings(settings, roles)}")
        out = _summary(entries)
        out.update(description=desc, log=log_path, styles=styles, subsets=list(hri_subsets),
                   per_subset={s: _summary([e for e in entries if e["subset"] == s]) for s in hri_subsets},
                   per_style={s: _summary([e for e in entries if e["style"] == s]) for s in styles},
                   per_subset_style={f"{s}/{st}": _summary([e for e in entries if e["subset"] == s
                                                            and e["style"] == st])
                                     for s in hri_subsets for st in styles})
        out["table_md"] = hri_table(out, heldout_style=world.HELDOUT_STYLE)
        _write_log(log_path, entries)
        return out
    else:
        raise ValueError(f"not a game evaluator: {name!r}")
    _write_log(log_path, entries)
    out = _summary(entries)
    out.update(description=desc, log=log_path)
    return out


HRI_COLUMNS = (("SR", ("scene", "human", "language", "all")), ("turns", ("mean",)))


def hri_table(out: dict[str, Any], heldout_style: str | None = None) -> str:
    """The HRI table: a row per user style (`heldout_style` marked as held out), then all styles."""
    def row(label, per_subset, overall):
        r = {"model": label, "SR/all": _x100(overall["success_rate"]), "turns/mean": overall["mean_turns"]}
        for s, v in per_subset.items():
            r[f"SR/{s}"] = _x100(v["success_rate"])
        return r

    rows = []
    for st in out["styles"]:
        label = f"{st} (held out)" if st == heldout_style else st
        per = {s: out["per_subset_style"][f"{s}/{st}"] for s in out["subsets"]}
        rows.append(row(label, per, out["per_style"][st]))
    rows.append(row("all styles", out["per_subset"], out))
    return metrics.format_benchmark_table(rows, HRI_COLUMNS)


def _x100(x):
    return None if x is None else 100.0 * x
