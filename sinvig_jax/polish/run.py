"""Polishing one chunk of kept self-play games, and the chunked, resumable run over a whole file.

Per chunk every step is ONE batched `llm.complete` call over the chunk's games (key points, scenarios,
enriched rewrites, simplified rewrites), then ONE batched Guesser call grounds every variant that parsed
and kept its meaning. A variant is accepted when its box hits the game's target (IoU > `min_iou`).

A polished game is one Record: the first accepted variant in its request / turns, and every accepted
variant in `meta.variants` (`[{"variant", "request", "turns"}]`), which training draws from at random
per example (`data_pipelines.records.pick_variant`). `meta.polish` ties it to its game and keeps the
key points, the scenarios, the chosen scenario, the LLM and each variant's verdict. A game with no
accepted variant keeps its raw dialogue (`fallback='raw'`, `meta.polish.fallback=True`) or is dropped
(`fallback='drop'`).
"""

from __future__ import annotations

import dataclasses
import logging
import re
import time
import zlib
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from data_pipelines import records as rec_lib
from sinvig_jax.boxes import box_iou
from sinvig_jax.polish import dialogue as dl
from sinvig_jax.polish import prompts as pr

log = logging.getLogger("sinvig_jax.polish")

MAX_EXAMPLES_LOGGED = 16  # readable before / after / why rows per chunk


class Guesser(Protocol):
    def ground_batch(self, images: Sequence[Any], requests: Sequence[str],
                     turns: Sequence[Sequence[tuple[str, str]]]) -> np.ndarray: ...


@dataclasses.dataclass(frozen=True)
class Settings:
    """What defines the polished data (a resume must match them)."""

    name: str = "polished_r1"
    seed: int = 0
    num_scenarios: int = 3
    max_tokens: int = 160
    temperature: float = 0.0
    min_iou: float = 0.5
    fallback: str = "raw"  # raw | drop
    rewrite: str = "dialogue"  # dialogue: one completion per rewrite | lines: one per utterance (prompts.py)

    def __post_init__(self):
        if self.fallback not in ("raw", "drop"):
            raise ValueError(f"fallback must be 'raw' or 'drop', got {self.fallback!r}")
        if self.rewrite not in pr.REWRITES:
            raise ValueError(f"rewrite must be one of {pr.REWRITES}, got {self.rewrite!r}")
        if self.num_scenarios < 1 or self.max_tokens < 8:
            raise ValueError("num_scenarios must be >= 1 and max_tokens >= 8")


def scenario_index(seed: int, key: str, n: int) -> int:
    """The scenario a game's enriched rewrite uses: drawn by (seed, game) alone."""
    return int(np.random.default_rng((int(seed), zlib.crc32(key.encode()))).integers(n))


def _count(counts: dict[str, float], key: str, n: float = 1) -> None:
    counts[key] = counts.get(key, 0) + n


def polish_chunk(llm, guesser: Guesser, games: Sequence[rec_lib.Record], settings: Settings,
                 images: Sequence[Any] | None = None) -> tuple[list[rec_lib.Record], dict[str, float], list[dict]]:
    """Polishes `games` (kept self-play Records): (polished Records, counts, logged examples).

    `images`: the games' images as the Guesser takes them (default: the records' encoded bytes).
    """
    t0 = time.perf_counter()
    gen = dict(max_tokens=settings.max_tokens, temperature=settings.temperature, seed=settings.seed)
    counts: dict[str, float] = {"games": len(games)}
    texts = [dl.format_dialogue(g.request, g.turns) for g in games]

    kp_out = llm.complete([pr.key_points(g.caption, t) for g, t in zip(games, texts, strict=True)], **gen)
    key_points = [dl.parse_bullets(o) for o in kp_out]
    _count(counts, "key_points/parsed", sum(bool(k) for k in key_points))
    kp_text = [pr.bullet_list(k) if k else o.strip()[:600] for k, o in zip(key_points, kp_out, strict=True)]

    sc_out = llm.complete([pr.scenarios(g.caption, g.request, k, settings.num_scenarios)
                           for g, k in zip(games, kp_text, strict=True)], **gen)
    scenarios = [dl.parse_bullets(o, settings.num_scenarios) for o in sc_out]
    _count(counts, "scenarios/parsed", sum(bool(s) for s in scenarios))
    chosen = [s[scenario_index(settings.seed, g.image_id, len(s))] if s else "at home"
              for g, s in zip(games, scenarios, strict=True)]

    lines = [2 * len(g.turns) + 1 for g in games]
    if settings.rewrite == "lines":
        en_out = _by_line(llm, [_utterances(g.request, g.turns) for g in games], gen,
                          lambda i, speaker, line: pr.enrich_line(games[i].caption, chosen[i], speaker, line))
    else:
        en_out = llm.complete([pr.enrich(g.caption, c, k, t, n) for g, c, k, t, n
                               in zip(games, chosen, kp_text, texts, lines, strict=True)], **gen)
    enriched = [_parse(o, g) for o, g in zip(en_out, games, strict=True)]
    # the simplified rewrite says the enriched one again; where that did not parse, the raw dialogue
    if settings.rewrite == "lines":
        src = [_utterances(*e) if not isinstance(e, dl.Rejected) else _utterances(g.request, g.turns)
               for e, g in zip(enriched, games, strict=True)]
        si_out = _by_line(llm, src, gen, lambda i, speaker, line: pr.simplify_line(line))
    else:
        simp_src = [dl.format_dialogue(*e) if not isinstance(e, dl.Rejected) else t
                    for e, t in zip(enriched, texts, strict=True)]
        si_out = llm.complete([pr.simplify(s, n) for s, n in zip(simp_src, lines, strict=True)], **gen)
    simplified = [_parse(o, g) for o, g in zip(si_out, games, strict=True)]

    # one Guesser call over every variant that parsed and kept its meaning
    verdicts: list[dict[str, str]] = [{} for _ in games]
    candidates = []
    for v, parsed in (("enriched", enriched), ("simplified", simplified)):
        for i, x in enumerate(parsed):
            if isinstance(x, dl.Rejected):
                verdicts[i][v] = f"{x.kind}: {x}"
                _count(counts, f"{v}/reject/{x.kind}")
            else:
                candidates.append((i, v, x))
    ious = np.zeros(0)
    if candidates:
        ims = [images[i] if images is not None else games[i].image for i, _, _ in candidates]
        boxes = guesser.ground_batch(ims, [x[0] for _, _, x in candidates], [x[1] for _, _, x in candidates])
        ious = box_iou(boxes, np.stack([games[i].target_box for i, _, _ in candidates]))
    accepted: list[list[dict[str, Any]]] = [[] for _ in games]
    for (i, v, (request, turns)), iou in zip(candidates, ious, strict=True):
        if iou > settings.min_iou:
            accepted[i].append({"variant": v, "request": request, "turns": [list(t) for t in turns]})
            verdicts[i][v] = f"accepted (IoU {iou:.2f})"
            _count(counts, f"{v}/accepted")
        else:
            verdicts[i][v] = f"ground:iou: the Guesser's box has IoU {iou:.2f} (needs > {settings.min_iou})"
            _count(counts, f"{v}/reject/ground:iou")

    out, examples = [], []
    for i, g in enumerate(games):
        meta_polish = {"game": g.image_id, "source": g.source, "llm": getattr(llm, "name", "llm"),
                       "key_points": key_points[i] or [kp_text[i]], "scenarios": scenarios[i], "scenario": chosen[i],
                       "verdicts": verdicts[i], "fallback": not accepted[i]}
        if accepted[i]:
            first = accepted[i][0]
            rec = dataclasses.replace(g, request=first["request"], turns=[tuple(t) for t in first["turns"]],
                                      meta={**g.meta, "polish": meta_polish, "variants": accepted[i]})
            _count(counts, "polished")
        elif settings.fallback == "raw":
            rec = dataclasses.replace(g, meta={**g.meta, "polish": meta_polish})
            _count(counts, "fallback_raw")
        else:
            _count(counts, "dropped")
            rec = None
        if rec is not None:
            try:
                rec.validate(require_dialogue=True, check_image=False)
            except rec_lib.InvalidRecordError as e:  # e.g. an utterance the record format refuses
                log.warning("dropping a polished game: %s", e)
                _count(counts, "invalid")
                rec = None
        if rec is not None:
            out.append(rec)
        if len(examples) < MAX_EXAMPLES_LOGGED:
            examples.append({"game": g.image_id, "caption": g.caption, "original": texts[i],
                             "key_points": key_points[i], "scenario": chosen[i],
                             "enriched": en_out[i].strip(), "simplified": si_out[i].strip(), "verdicts": verdicts[i]})
    counts["records"] = len(out)
    counts["variants"] = float(sum(len(a) for a in accepted))
    counts["seconds"] = time.perf_counter() - t0
    return out, counts, examples


LINE_MAX_TOKENS = 48  # one rewritten utterance (rewrite='lines'); the tabletop's are 3-15 words


def _utterances(request: str, turns: Sequence[tuple[str, str]]) -> list[tuple[str, str]]:
    """[(speaker, utterance)] of a dialogue in order: the request, then each question and answer."""
    return [("human", request)] + [x for q, a in turns for x in (("agent", q), ("human", a))]


def _first_line(text: str) -> str:
    """An LLM's one-line answer: its first non-empty line, without quotes or a speaker tag."""
    line = next((ln.strip() for ln in text.splitlines() if ln.strip()), "")
    line = re.sub(r"^(?:new |rewritten |simplified )?line\s*:\s*", "", line, flags=re.IGNORECASE)
    m = dl.SPEAKER_TAG.match(line)
    return (m.group(1) if m else line).strip().strip('"').strip()


def _by_line(llm, dialogues: Sequence[Sequence[tuple[str, str]]], gen: dict, prompt) -> list[str]:
    """Every utterance of every dialogue rewritten by one batched `llm.complete` (prompt(i, speaker, line)
    for dialogue i), put back together as dialogue text in the original order and speakers, which
    `_parse` then checks like a whole rewrite. An empty rewritten line leaves the dialogue unparsable."""
    index = [(i, sp, u) for i, d in enumerate(dialogues) for sp, u in d]
    outs = llm.complete([prompt(i, sp, u) for i, sp, u in index],
                        **{**gen, "max_tokens": min(int(gen["max_tokens"]), LINE_MAX_TOKENS)})
    texts: list[list[str]] = [[] for _ in dialogues]
    for (i, sp, _), out in zip(index, outs, strict=True):
        texts[i].append(f"{sp}: {_first_line(out)}")
    return ["\n".join(t) for t in texts]


def _parse(text: str, game: rec_lib.Record) -> tuple[str, list[tuple[str, str]]] | dl.Rejected:
    try:
        request, turns = dl.parse_dialogue(text, len(game.turns))
        dl.check_meaning(game.turns, turns)
        if (request, turns) == (game.request.lower(), [(q.lower(), a.lower()) for q, a in game.turns]):
            raise dl.Rejected("unchanged", "the rewrite repeats the dialogue word for word")
        return request, turns
    except dl.Rejected as e:
        return e
