"""Evaluation: the InViG benchmark protocol, cross-validation of roles, and the HRI bench.

    python -m sinvig_jax.evaluate --checkpoint workdirs/tabletop_r0 --data data/tabletop --split test \\
        --out results/r0_test.json
    python -m sinvig_jax.evaluate --checkpoint R0 --oracle R2 --split test --out r0q_r2o.json   # roles mixed
    python -m sinvig_jax.evaluate --checkpoint R0 --split test --evals ivg \\
        --crossval "q=R0,g=R0,o=R2;q=R2,g=R2,o=R2" --out crossval.json                       # paper Table 3
    python -m sinvig_jax.evaluate --checkpoint R0 --crossval configs/crossval_example.py --out cv.json
    python -m sinvig_jax.evaluate --checkpoint R0 --split hri --out hri.json                 # HRI bench

Writes OUT (JSON), OUT with .md (the paper's detailed table MT-VQG | MT-VQA | MT-VG | IVG, then the
baselines, cross-validation and HRI tables, and the command that reproduces them), and, for game
evaluators, a readable per-game log OUT with .<evaluator>_games.jsonl.

Sections (`--evals`, default by split: see sinvig_jax/evaluators/__init__.py):
* mt_vqg / mt_vqa: the Questioner's next question / the Oracle's next answer on every ground-truth
  prefix; BLEU-1/4, ROUGE-L, METEOR, CIDEr (SPICE, or why it is unavailable); R@1, R@5, mean rank of
  the truth among VisDial-style candidates (count and sampling recorded under "candidates").
* mt_vg: the Guesser on full ground-truth dialogues: success rate (IoU > 0.5), mean IoU.
* baselines: the same Guesser with the request only, a seeded object-sized random box, a random
  scene object (and, on tabletop data, a random object among those the request fits).
* ivg: self-play games (the batched engine; the model's own Oracle answers); ivg_user: the same
  games answered by the tabletop world's scripted user; hri: the hri split's 3 subsets with scripted
  users of several styles (incl. the held-out one), per subset and per style.
* --crossval: IVG for each role assignment (rows of the paper's Table 3).

JSON layout: {"command", "split", "data", "settings", "roles", "num_records", "skipped_records",
"sections": {name: {...}}, "unavailable": {name: reason}, "timing_s": {name: s}, "table": rows,
"crossval": {...}}. Numbers are fractions in [0, 1] in the JSON and x100 in the markdown tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import shlex
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from sinvig_jax import cli, metrics, setup_cli_logging
from sinvig_jax.checkpoint import WEIGHTS
from sinvig_jax.evaluators import EVALUATORS, default_evals
from sinvig_jax.evaluators.common import ROLE_NAMES, EvalData, Role, RoleAssignment, load_role
from sinvig_jax.prompts import Task

log = logging.getLogger("sinvig_jax.evaluate")

ROLE_KEYS = {"q": "questioner", "questioner": "questioner", "g": "guesser", "guesser": "guesser",
             "o": "oracle", "oracle": "oracle"}


@dataclasses.dataclass(frozen=True)
class Settings:
    """Evaluation options (the CLI flags); None = the checkpoint config's decode.* value."""

    split: str = "test"
    max_examples: int | None = None
    beam_size: int | None = None
    max_len: int | None = None
    max_turns: int | None = None
    stop_threshold: float | None = None
    batch_size: int = 32
    score_batch_size: int = 256
    num_candidates: int = 100
    seed: int = 0
    styles: tuple[str, ...] = ()
    text_metrics: tuple[str, ...] = metrics.TEXT_METRICS
    ivg_request: str = "dataset"  # ivg: the record's request, or 'oracle': the model's Oracle states it
    progress: bool = True

    def beam(self, role: Role) -> int:
        return int(self.beam_size if self.beam_size is not None else role.config.get("decode", {}).get("beam_size", 1))


# --------------------------------------------------------------------------------------------------
# Role assignments (cross-validation)
# --------------------------------------------------------------------------------------------------
def parse_assignment(spec: str, default: dict[str, str], aliases: dict[str, str] | None = None) -> dict[str, str]:
    """'q=DIR1,g=DIR1,o=DIR2' -> {'questioner': DIR1, 'guesser': DIR1, 'oracle': DIR2}; a missing role
    takes `default`'s; a value naming an alias (a crossval config's `checkpoints`) resolves to its dir."""
    aliases = aliases or {}
    out = dict(default)
    for part in filter(None, (p.strip() for p in spec.split(","))):
        key, eq, value = part.partition("=")
        if not eq or key.strip().lower() not in ROLE_KEYS or not value.strip():
            raise ValueError(f"bad role assignment {part!r} in {spec!r}: want q=DIR,g=DIR,o=DIR")
        out[ROLE_KEYS[key.strip().lower()]] = aliases.get(value.strip(), value.strip())
    missing = [r for r in ROLE_NAMES if not out.get(r)]
    if missing:
        raise ValueError(f"role assignment {spec!r} gives no checkpoint for {missing} (and no --checkpoint)")
    return out


def parse_crossval(spec: str, default: dict[str, str]) -> tuple[list[dict[str, str]], dict[str, str]]:
    """--crossval value: 'a1;a2;...' or a config file (configs/crossval_example.py[:arg]) whose
    get_config() holds `checkpoints` {alias: dir} and `assignments` ['q=alias,g=alias,o=alias', ...].
    Returns the assignments (role -> dir) and dir -> display name."""
    aliases: dict[str, str] = {}
    path = spec.partition(":")[0]
    if path.endswith(".py") and os.path.isfile(path):
        from sinvig_jax.config_lib import load_config_file

        cfg = load_config_file(spec)
        aliases = {str(k): str(v) for k, v in dict(cfg.get("checkpoints", {})).items()}
        items = [str(a) for a in cfg.assignments]
    else:
        items = [s for s in (p.strip() for p in spec.split(";")) if s]
    if not items:
        raise ValueError(f"--crossval {spec!r} holds no assignment")
    names = {v: k for k, v in aliases.items()}
    return [parse_assignment(s, default, aliases) for s in items], names


def load_assignment(dirs: dict[str, str], *, names: dict[str, str] | None = None, tokenizer: str | None = None,
                    data_dir: str | None = None, which: str = "latest", weights: str = "auto") -> RoleAssignment:
    names = names or {}
    roles = {r: load_role(d, name=names.get(d), tokenizer_path=tokenizer, data_dir=data_dir, which=which,
                          weights=weights)
             for r, d in dirs.items()}
    return RoleAssignment(**roles)


# --------------------------------------------------------------------------------------------------
# Running the evaluators
# --------------------------------------------------------------------------------------------------
def _bar_factory(settings: Settings):
    if not settings.progress:
        return lambda **kw: None
    from tqdm import tqdm

    return lambda **kw: tqdm(unit="ex", dynamic_ncols=True, mininterval=1.0, leave=False, **kw)


def run_section(name: str, roles: RoleAssignment, data: EvalData, settings: Settings, *, out_stem: str,
                scorer=None) -> dict[str, Any]:
    """One evaluator's results (raises SectionUnavailable when it does not apply to this data)."""
    from sinvig_jax.evaluators import dialogue_text, games, grounding

    bars = _bar_factory(settings)
    if name in ("mt_vqg", "mt_vqa"):
        task, role = (Task.QUESTIONER, roles.questioner) if name == "mt_vqg" else (Task.ORACLE_ANSWER, roles.oracle)
        return dialogue_text.evaluate_next_utterance(
            task, role, data, beam_size=settings.beam(role), batch_size=settings.batch_size,
            score_batch_size=settings.score_batch_size, num_candidates=settings.num_candidates,
            seed=settings.seed, max_len=settings.max_len, text_metric_names=settings.text_metrics, scorer=scorer,
            progress_factory=bars)
    if name == "mt_vg":
        pb = bars(total=len(data), desc="mt_vg: ground")
        return grounding.mt_vg(roles.guesser, data, beam_size=settings.beam(roles.guesser),
                               batch_size=settings.batch_size, progress=pb)
    if name == "baselines":
        pb = bars(total=len(data), desc="baselines: no-dialogue guesser")
        return grounding.baselines(roles.guesser, data, beam_size=settings.beam(roles.guesser),
                                   batch_size=settings.batch_size, seed=settings.seed, progress=pb)
    if name in ("ivg", "ivg_user", "hri"):
        return games.evaluate(name, roles, data, settings, log_path=f"{out_stem}.{name}_games.jsonl",
                              progress_factory=bars)
    raise ValueError(f"unknown evaluator {name!r}; known: {EVALUATORS}")


def evaluate(roles: RoleAssignment, data: EvalData, settings: Settings, evals: Sequence[str], *,
             out_stem: str, scorer=None) -> dict[str, Any]:
    """{'sections', 'unavailable', 'timing_s'} for the given evaluators."""
    from sinvig_jax.evaluators.games import SectionUnavailable

    sections, unavailable, timing = {}, {}, {}
    for name in evals:
        t0 = time.perf_counter()
        try:
            res = run_section(name, roles, data, settings, out_stem=out_stem, scorer=scorer)
        except SectionUnavailable as e:
            unavailable[name] = str(e)
            log.warning("%s: unavailable: %s", name, e)
            continue
        if isinstance(res, dict) and set(res) == {"unavailable"}:
            unavailable[name] = res["unavailable"]
            continue
        sections[name] = res
        timing[name] = round(time.perf_counter() - t0, 2)
        log.info("%s done in %.1f s", name, timing[name])
    return {"sections": sections, "unavailable": unavailable, "timing_s": timing}


# --------------------------------------------------------------------------------------------------
# Report: table rows, JSON, markdown
# --------------------------------------------------------------------------------------------------
def table_rows(label: str, sections: dict[str, Any]) -> list[dict[str, Any]]:
    """Rows for `metrics.format_benchmark_table`: the model, its scripted-user IVG, and baselines."""
    vqg, vqa, vg, ivg = (sections.get(k) for k in ("mt_vqg", "mt_vqa", "mt_vg", "ivg"))
    rows = [metrics.benchmark_row(
        label,
        vqg_text=vqg["_text_metrics"] if vqg else None, vqg_retrieval=vqg.get("retrieval") if vqg else None,
        vqa_text=vqa["_text_metrics"] if vqa else None, vqa_retrieval=vqa.get("retrieval") if vqa else None,
        vg_success=vg["success_rate"] if vg else None,
        ivg_success=ivg["success_rate"] if ivg else None, ivg_turns=ivg["mean_turns"] if ivg else None)]
    user = sections.get("ivg_user")
    if user:
        rows.append(metrics.benchmark_row(f"{label}, scripted user as Oracle", ivg_success=user["success_rate"],
                                          ivg_turns=user["mean_turns"]))
    base = sections.get("baselines") or {}
    for key, title in (("no_dialogue", "Guesser without dialogue (request only)"),
                       ("random_candidate", "random object the request fits"),
                       ("random_object", "random scene object"), ("random_box", "random object-sized box")):
        if key in base:
            rows.append(metrics.benchmark_row(title, vg_success=base[key]["success_rate"]))
    return rows


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items() if not str(k).startswith("_")}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}"


def render_markdown(result: dict[str, Any], rows: list[dict[str, Any]]) -> str:
    sec, unav = result["sections"], result["unavailable"]
    lines = [f"# Evaluation: `{result['split']}` split of `{result['data']}`", "",
             "Reproduce:", "", "```", result["command"], "```", ""]
    for r, d in result["roles"].items():
        lines.append(f"- {r}: `{d['path']}` (step {d['step']})")
    lines += ["", f"{result['num_records']} labeled records ({result['skipped_records']} skipped). "
              f"Settings: {json.dumps(result['settings'])}", "",
              "## InViG benchmark (detailed table)", "",
              "Text metrics, R@k and success rates in %, CIDEr x100; MeanRank and turns as they are.", "",
              metrics.format_benchmark_table(rows)]
    notes = []
    for name in ("mt_vqg", "mt_vqa"):
        s = sec.get(name)
        if s:
            c = s["candidates"]
            cand = (f"{c['count']} candidates per query ({c['sampling']})" if "count" in c
                    else f"retrieval unavailable: {c['unavailable']}")
            notes.append(f"- {name}: {s['n_queries']} prefixes of {s['n_dialogues']} dialogues; {cand}.")
            for m, why in s["unavailable"].items():
                notes.append(f"  - {m} unavailable: {why}")
    if "mt_vg" in sec:
        v = sec["mt_vg"]
        notes.append(f"- mt_vg: {v['n']} dialogues, mean IoU {v['mean_iou']:.3f}; SR on the "
                     f"{v['n_with_turns']} with >= 1 turn: {_pct(v['success_rate_with_turns'])}; boxes on some "
                     f"object (IoU > 0.5) {_pct(v['object_hit_rate'])}, of which on the target "
                     f"{_pct(v['target_given_object'])} (1 / objects: {_pct(v['chance_given_object'])}).")
        wo = v.get("wrong_object")
        if wo and wo["n"]:
            notes.append(f"  - on another object than the target ({wo['n']}): one the request fits "
                         f"{_pct(wo['request_candidate'])}, of the target's category {_pct(wo['same_category'])}.")
            if wo.get("excluded_by"):
                notes.append("  - the turn that rules out those the request fits (picks, their share / the share "
                             "of all such candidates): " + ", ".join(
                                 f"{kind} {e['n']} ({_pct(e['picks'])}) / {_pct(e['candidates'])}"
                                 for kind, e in wo["excluded_by"].items()) + ".")
    for name in ("ivg", "ivg_user", "hri"):
        if name in sec:
            s = sec[name]
            notes.append(f"- {name}: {s['n']} games, SR {_pct(s['success_rate'])}, mean turns "
                         f"{s['mean_turns']:.2f}, {s['description']}.")
            sva = s.get("stop_vs_ambiguity")
            if sva:
                notes.append("  - stop predictor: " + "; ".join(
                    f"{k} requests ({v['n']}): first p_yes {v['first_p_yes']:.2f}, asked in {_pct(v['asked'])}%, "
                    f"SR {_pct(v['success_rate'])}" for k, v in sva.items() if v["n"]))
    for name, why in unav.items():
        notes.append(f"- {name}: n/a ({why})")
    lines += notes + [""]

    base = sec.get("baselines")
    if base or "mt_vg" in sec:
        lines += ["## Grounding baselines (same code as MT-VG)", "",
                  "| Guesser | SR | SR (dialogues with >= 1 turn) | mean IoU | on an object | on another object: one "
                  "the request fits | note |", "|:---|:---:|:---:|:---:|:---:|:---:|:---|"]
        entries = ([("full ground-truth dialogue (MT-VG)", sec["mt_vg"], "")] if "mt_vg" in sec else [])
        for key, val in (base or {}).items():
            note = val.get("description", "")
            if "expected_success_rate" in val:
                note += f"; expected SR over the draw {_pct(val['expected_success_rate'])}"
            entries.append((key, val, note))
        for title, v, note in entries:
            wo = v.get("wrong_object") or {}
            lines.append(f"| {title} | {_pct(v['success_rate'])} | {_pct(v['success_rate_with_turns'])} | "
                         f"{v['mean_iou']:.3f} | {_pct(v.get('object_hit_rate'))} | "
                         f"{_pct(wo.get('request_candidate'))} | {note} |")
        lines.append("")
    if sec.get("mt_vg", {}).get("by_clue"):
        lines += clue_table(sec["mt_vg"], (base or {}).get("no_dialogue"))
    if "hri" in sec:
        lines += ["## HRI bench (scripted users)", "", sec["hri"]["table_md"], ""]
    if result.get("crossval"):
        lines += ["## Cross-validation (paper Table 3 layout)", "", result["crossval"]["table_md"], ""]
    return "\n".join(lines)


def clue_table(mt_vg: dict[str, Any], no_dialogue: dict[str, Any] | None) -> list[str]:
    """Markdown lines: MT-VG (and the request-only Guesser) split by `grounding.clue_breakdown`."""
    other = (no_dialogue or {}).get("by_clue") or {}
    lines = ["## MT-VG by what the Guesser needed (tabletop metadata)", "",
             "`initial_candidates`: objects the request fits (1: the request alone decides); `deciding_clue`: "
             "the topic of the first turn that leaves one candidate; `held_out`: the record's held-out parts "
             "(the formal style, a held-out colour-category pair as the target; none in train).", "",
             "| split | group | n | MT-VG SR | request-only SR | on the target, of boxes on an object |",
             "|:---|:---|---:|:---:|:---:|:---:|"]
    for split, groups in mt_vg["by_clue"].items():
        for g, v in groups.items():
            nd = other.get(split, {}).get(g)
            lines.append(f"| {split} | {g} | {v['n']} | {_pct(v['success_rate'])} | "
                         f"{_pct(nd['success_rate']) if nd else '-'} | {_pct(v['target_given_object'])} |")
    return lines + [""]


CROSSVAL_COLUMNS = (("Roles", ("Questioner", "Guesser", "Oracle")), ("IVG", ("SR", "turns")))


def crossval_table(entries: list[dict[str, Any]]) -> str:
    rows = []
    for e in entries:
        r = {"model": e["label"], "Roles/Questioner": e["roles"]["questioner"]["name"],
             "Roles/Guesser": e["roles"]["guesser"]["name"], "Roles/Oracle": e["roles"]["oracle"]["name"]}
        ivg = e.get("ivg")
        if ivg:
            r["IVG/SR"], r["IVG/turns"] = 100 * ivg["success_rate"], ivg["mean_turns"]
        rows.append(r)
    return metrics.format_benchmark_table(rows, CROSSVAL_COLUMNS, digits=1)


def run(args: argparse.Namespace, argv: Sequence[str], scorer=None) -> dict[str, Any]:
    default = {r: getattr(args, r) or args.checkpoint for r in ROLE_NAMES}
    if not any(default.values()) and not args.crossval:
        raise ValueError("give --checkpoint (or --questioner/--guesser/--oracle, or --crossval)")
    settings = Settings(split=args.split, max_examples=args.max_examples, beam_size=args.beam_size,
                        max_len=args.max_len, max_turns=args.max_turns, stop_threshold=args.stop_threshold,
                        batch_size=args.batch_size, score_batch_size=args.score_batch_size,
                        num_candidates=args.num_candidates, seed=args.seed,
                        styles=tuple(s for s in (args.styles or "").split(",") if s),
                        text_metrics=tuple(m.strip() for m in args.text_metrics.split(",") if m.strip()),
                        ivg_request=args.ivg_request,
                        progress=not args.no_progress)
    cv_assignments, cv_names = parse_crossval(args.crossval, default) if args.crossval else ([], {})
    main_dirs = default if all(default.values()) else cv_assignments[0]
    load = dict(tokenizer=args.tokenizer, which=args.which, weights=args.weights)
    roles = load_assignment(main_dirs, names=cv_names, data_dir=args.data, **load)
    data_dir = args.data or str(roles.guesser.config.data.dir)
    data = EvalData.load(data_dir, args.split, args.max_examples)
    evals = [e.strip() for e in args.evals.split(",") if e.strip()] if args.evals else list(default_evals(args.split))
    unknown = set(evals) - set(EVALUATORS)
    if unknown:
        raise ValueError(f"unknown evaluators {sorted(unknown)}; known: {EVALUATORS}")
    out_stem = os.path.splitext(args.out)[0]
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    command = "python -m sinvig_jax.evaluate " + shlex.join(argv)
    result: dict[str, Any] = {
        "command": command, "split": args.split, "data": data_dir,
        "settings": dataclasses.asdict(settings) | {"evals": evals},
        "roles": roles.describe(), "num_records": len(data), "skipped_records": data.skipped,
    }
    result.update(evaluate(roles, data, settings, evals, out_stem=out_stem, scorer=scorer))
    rows = table_rows(roles.label(), result["sections"])
    result["table"] = rows
    if cv_assignments:
        entries = []
        for i, dirs in enumerate(cv_assignments):
            a = load_assignment(dirs, names=cv_names, data_dir=data_dir, **load)
            res = evaluate(a, data, settings, ["ivg"], out_stem=f"{out_stem}.crossval{i}")
            entries.append({"label": a.label(), "roles": a.describe(), "ivg": res["sections"].get("ivg"),
                            "unavailable": res["unavailable"]})
        result["crossval"] = {"entries": entries, "table_md": crossval_table(entries)}
    markdown = render_markdown(result, rows)
    md_path = out_stem + ".md"
    with open(md_path, "w", encoding="utf-8") as f:
        f.write(markdown)
    with open(args.out, "w", encoding="utf-8") as f:
        json.dump(_jsonable(result), f, indent=1)
    result["markdown_path"] = md_path
    return result


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sinvig_jax.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", help="workdir playing every role not given separately")
    p.add_argument("--questioner", help="workdir of the Questioner (and the stop predictor)")
    p.add_argument("--guesser", help="workdir of the Guesser")
    p.add_argument("--oracle", help="workdir of the Oracle")
    p.add_argument("--which", default="latest", choices=("latest", "best"), help="checkpoint of each workdir")
    p.add_argument("--weights", default="auto", choices=WEIGHTS,
                   help="the trained parameters (auto and raw alike)")
    p.add_argument("--data", help="record directory (default: the Guesser checkpoint's config.data.dir)")
    p.add_argument("--split", default="test", help="record file stem: test, val, hri, ...")
    p.add_argument("--out", required=True, help="results JSON; the markdown goes next to it (.md)")
    p.add_argument("--evals", help=f"comma-separated subset of {','.join(EVALUATORS)} (default by split)")
    p.add_argument("--crossval", help="'q=DIR,g=DIR,o=DIR;...' or configs/crossval_example.py: IVG per assignment")
    p.add_argument("--max_examples", type=int, help="evaluate the first N labeled records")
    p.add_argument("--beam_size", type=int, help="beam for every generation (default config.decode.beam_size)")
    p.add_argument("--max_len", type=int, help="max generated text tokens (default config.decode.max_question_len)")
    p.add_argument("--max_turns", type=int, help="self-play turn cap (default config.decode.max_turns)")
    p.add_argument("--stop_threshold", type=float, help="self-play stop threshold (default config.decode)")
    p.add_argument("--batch_size", type=int, default=32, help="rows per generation call")
    p.add_argument("--score_batch_size", type=int, default=256, help="query x candidate rows per scoring call")
    p.add_argument("--num_candidates", type=int, default=100, help="multi-choice candidates per query")
    p.add_argument("--ivg_request", default="dataset", choices=("dataset", "oracle"),
                   help="ivg games start from the record's request, or from one the model's Oracle states")
    p.add_argument("--styles", help="hri: simulated user styles (default: all, incl. the held-out 'formal')")
    p.add_argument("--text_metrics", default=",".join(metrics.TEXT_METRICS),
                   help="COCO metrics for mt_vqg / mt_vqa (METEOR's JVM takes ~10 s per call)")
    p.add_argument("--seed", type=int, default=0, help="candidate sampling, random baselines, simulated users")
    p.add_argument("--tokenizer", help="override each checkpoint's config.tokenizer.path")
    p.add_argument("--no_progress", action="store_true", help="no tqdm bars")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    cli.add_debug_flag(parser)
    args = parser.parse_args(argv)
    setup_cli_logging()

    def main_() -> None:
        result = run(args, [a for a in argv if a != "--debug"])
        with open(result["markdown_path"], encoding="utf-8") as f:
            print(f.read())
        print(f"wrote {args.out} and {result['markdown_path']}")

    return cli.run(main_, debug=args.debug)


if __name__ == "__main__":
    from sinvig_jax.malloc import reexec_with_tunables

    reexec_with_tunables()  # once, with glibc settings that keep XLA's freed buffers (malloc.py)
    raise SystemExit(main())
