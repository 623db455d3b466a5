"""`python -m sinvig_jax.polish`: LLM polishing of kept self-play games (the paper's four steps) + a filter.

    python -m sinvig_jax.polish --data data/selfplay_r1/selfplay_r1.arrayrecord --out data/polished_r1 \\
        --checkpoint workdirs/tabletop_r0 --llm local
    python -m sinvig_jax.polish ... --llm openai:qwen2.5-7b-instruct@http://127.0.0.1:8000/v1 --num_shards 8 --shard 3
    python -m sinvig_jax.polish --out data/polished_r1 --merge          # once every shard is done

Per game: key points, scenarios, an enriched rewrite for one scenario, a simplified rewrite
(`sinvig_jax/polish/prompts.py`); each rewrite is kept only if it parses with the game's turn structure,
keeps each answer's meaning and the round's Guesser (`--checkpoint`) still grounds it on the target
(`sinvig_jax/polish/run.py`). Output OUT, laid out as `sinvig_jax.chunked` says, plus:
    llm_cache/                every prompt's completion (a resumed run asks the LLM nothing twice)
    parts/*.examples.jsonl     before / after / why for the first games of every chunk (`read_examples`)
    summary.json               the counts so far: acceptance per step and variant, rejection reasons
    logs/sSSS/                 per-chunk metrics (JSONL + TensorBoard)
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import logging
import os
import time
from typing import Any

from data_pipelines import records as rec_lib
from sinvig_jax import chunked, cli
from sinvig_jax.polish import prompts as pr
from sinvig_jax.polish.run import Settings, polish_chunk

log = logging.getLogger("sinvig_jax.polish")
SUMMARY_FILE, CACHE_DIR, EXAMPLES_SUFFIX = "summary.json", "llm_cache", ".examples.jsonl"


def summarize(out: str) -> dict[str, Any]:
    """Totals over every published chunk, with acceptance rates per step and variant; OUT/summary.json."""
    run, chunks, total = chunked.sum_parts(out)
    games = total.get("games", 0) or 0
    rate = lambda k: round(total.get(k, 0) / games, 4) if games else 0.0  # noqa: E731
    s: dict[str, Any] = {"name": run["name"], "chunks_done": chunks, "chunks_total": run["chunks_total"],
                         "counts": total, "llm": run["llm"],
                         "acceptance": {"key_points_parsed": rate("key_points/parsed"),
                                        "scenarios_parsed": rate("scenarios/parsed"),
                                        **{v: rate(f"{v}/accepted") for v in pr.VARIANTS},
                                        "games_polished": rate("polished")},
                         "rejections": {v: {k.split("/reject/", 1)[1]: int(n) for k, n in sorted(total.items())
                                            if k.startswith(f"{v}/reject/")} for v in pr.VARIANTS}}
    if games and total.get("seconds"):
        s["games_per_s"] = round(games / total["seconds"], 3)
    chunked.write_json(os.path.join(out, SUMMARY_FILE), s)
    return s


def load_guesser(args):
    from sinvig_jax.agent import Agent

    return Agent.load(args.checkpoint, tokenizer_path=args.tokenizer, max_batch=args.max_batch)


def make_llm(args):
    from sinvig_jax import llm as llm_lib

    if args.llm == "identity":
        return pr.IdentityLLM()
    backend = llm_lib.make(args.llm, **({"max_batch": args.llm_batch} if args.llm.startswith("local") else {}))
    return llm_lib.cached(backend, os.path.join(args.out, CACHE_DIR))


def run(args, *, llm=None, guesser=None) -> dict[str, Any]:
    """Polishes this shard's chunks that are not done yet; `llm` / `guesser` replace --llm / --checkpoint."""
    from tqdm import tqdm

    from sinvig_jax.agent import prepare_image
    from sinvig_jax.fingerprint import file_fingerprint
    from sinvig_jax.metric_writers import MetricWriter

    settings = Settings(name=args.name, seed=args.seed, num_scenarios=args.num_scenarios, max_tokens=args.max_tokens,
                        temperature=args.temperature, min_iou=args.min_iou, fallback=args.fallback,
                        rewrite=args.rewrite)
    reader = rec_lib.RecordReader(args.data)  # FileNotFoundError names the file
    n = len(reader) if args.max_games is None else min(len(reader), args.max_games)
    os.makedirs(args.out, exist_ok=True)
    llm = llm if llm is not None else make_llm(args)
    guesser = guesser if guesser is not None else load_guesser(args)
    run_info = {**dataclasses.asdict(settings), "input": os.path.basename(args.data),
                "input_records": n, "input_sha256": file_fingerprint(args.data), "chunk": args.chunk,
                "num_shards": args.num_shards, "llm": getattr(llm, "name", "llm"),
                "guesser": getattr(guesser, "name", "guesser"), "prompts_sha": _prompts_digest(settings.rewrite),
                "chunks_total": chunked.chunks_total(n, args.num_shards, args.chunk)}
    if settings.rewrite == "dialogue":  # as runs written before the setting existed, which then resume
        del run_info["rewrite"]
    chunked.check_run(args.out, run_info)
    chunks = chunked.shard_chunks(n, args.shard, args.num_shards, args.chunk)
    stem = lambda c: chunked.part_stem(args.out, settings.name, args.shard, args.num_shards, c)  # noqa: E731
    todo = [c for c in range(len(chunks)) if not chunked.is_done(stem(c))]
    log.info("shard %d/%d: %d games in %d chunks, %d already done", args.shard, args.num_shards,
             sum(map(len, chunks)), len(chunks), len(chunks) - len(todo))
    writer = MetricWriter(os.path.join(args.out, "logs", f"s{args.shard:03d}"))
    bar = tqdm(total=sum(len(chunks[c]) for c in todo), unit="game", disable=args.no_progress, desc="polish")
    done_games = sum(len(chunks[c]) for c in range(len(chunks)) if c not in todo)
    t0, polished = time.perf_counter(), 0
    try:
        for c in todo:
            games = [reader[i] for i in chunks[c]]
            images = [prepare_image(g.image) for g in games]
            records, counts, examples = polish_chunk(llm, guesser, games, settings, images)
            _write_jsonl(stem(c) + EXAMPLES_SUFFIX, examples)  # before the chunk is published
            chunked.publish(stem(c), counts, records)
            done_games += len(games)
            polished += int(counts.get("polished", 0))
            g = max(counts["games"], 1)
            writer.write(done_games, {f"polish/{v}_accept": counts.get(f"{v}/accepted", 0) / g for v in pr.VARIANTS}
                         | {"polish/polished": counts.get("polished", 0) / g,
                            "polish/games_per_s": counts["games"] / max(counts["seconds"], 1e-9)})
            bar.update(len(games))
            bar.set_postfix(polished=f"{polished}")
    finally:
        bar.close()
        writer.close()
        reader.close()
    summary = summarize(args.out)
    summary["this_run"] = {"seconds": round(time.perf_counter() - t0, 2), "polished": polished}
    if args.num_shards == 1 and summary["chunks_done"] == summary["chunks_total"]:
        path, count = chunked.merge(args.out)
        summary["merged"] = {"path": path, "records": count}
    return summary


def _prompts_digest(rewrite: str = "dialogue") -> str:
    """A digest of the templates a run uses (a run of the default rewrite mode keeps its digest)."""
    import hashlib

    rewrites = [pr.ENRICH, pr.SIMPLIFY] if rewrite == "dialogue" else [pr.ENRICH_LINE, pr.SIMPLIFY_LINE]
    text = "\n".join([pr.SYSTEM, pr.KEY_POINTS, pr.SCENARIOS, *rewrites])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _write_jsonl(path: str, rows: list[dict]) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        f.writelines(json.dumps(r, ensure_ascii=False, sort_keys=True) + "\n" for r in rows)
    os.replace(tmp, path)


def read_examples(out: str) -> list[dict]:
    """The logged before / after / why rows of every published chunk, in chunk order."""
    rows = []
    for p in sorted(glob.glob(os.path.join(out, chunked.PARTS_DIR, f"*{EXAMPLES_SUFFIX}"))):
        if chunked.is_done(p[:-len(EXAMPLES_SUFFIX)]):
            with open(p, encoding="utf-8") as f:
                rows += [json.loads(line) for line in f]
    return rows


def _cell(text: str) -> str:
    return "<br>".join(line.strip() for line in str(text).splitlines() if line.strip()).replace("|", "/")


def examples_markdown(out: str, n: int) -> str:
    """The first `n` logged games of OUT side by side: original, enriched and simplified rewrite, verdicts."""
    rows = read_examples(out)[:n]
    lines = ["| game | original | enriched rewrite (scenario) | simplified rewrite | verdicts |",
             "|---|---|---|---|---|"]
    for r in rows:
        verdicts = "; ".join(f"{v}: {w}" for v, w in sorted(r["verdicts"].items()))
        lines.append(f"| {r['game']} | {_cell(r['original'])} | {_cell(r['enriched'])}<br>(*{_cell(r['scenario'])}*) | "
                     f"{_cell(r['simplified'])} | {_cell(verdicts)} |")
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sinvig_jax.polish", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="output directory (resumed when it holds this run)")
    p.add_argument("--merge", action="store_true", help="only merge OUT's finished shards")
    p.add_argument("--show", type=int, default=0, metavar="N",
                   help="only print the first N logged games of OUT side by side (markdown)")
    p.add_argument("--data", help="kept self-play games (a .arrayrecord, e.g. OUT/selfplay_r1.arrayrecord)")
    p.add_argument("--checkpoint", help="the round's model: its Guesser re-grounds every rewrite")
    p.add_argument("--tokenizer", default=None, help="tokenizer model (default: the checkpoint config's)")
    p.add_argument("--llm", default="local", help="LLM backend: local | local:FILE.gguf | openai:MODEL@URL | identity "
                   "(no LLM: every rewrite is the dialogue itself, a control)")
    p.add_argument("--llm_batch", type=int, default=32, help="prompts per local LLM call")
    p.add_argument("--name", default="polished_r1", help="the merged file's name")
    p.add_argument("--max_games", type=int, default=None, help="the first N games only")
    p.add_argument("--num_scenarios", type=int, default=3)
    p.add_argument("--max_tokens", type=int, default=160, help="tokens per LLM completion")
    p.add_argument("--temperature", type=float, default=0.0)
    p.add_argument("--min_iou", type=float, default=0.5, help="the Guesser's IoU a rewrite needs to be kept")
    p.add_argument("--rewrite", default="dialogue", choices=pr.REWRITES,
                   help="dialogue: the LLM rewrites each dialogue at once; lines: each utterance alone, the "
                        "dialogue put back in order (for small LLMs that do not keep the line format)")
    p.add_argument("--fallback", default="raw", choices=("raw", "drop"),
                   help="a game with no accepted rewrite keeps its raw dialogue, or is dropped")
    p.add_argument("--chunk", type=int, default=64, help="games per published chunk (one LLM batch per step)")
    p.add_argument("--num_shards", type=int, default=1)
    p.add_argument("--shard", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max_batch", type=int, default=64, help="rows per Guesser call")
    p.add_argument("--no_progress", action="store_true")
    cli.add_debug_flag(p)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")

    def go() -> int:
        if args.show:
            print(examples_markdown(args.out, args.show), end="")
            return 0
        if args.merge:
            path, count = chunked.merge(args.out)
            summary = {**summarize(args.out), "merged": {"path": path, "records": count}}
        else:
            if not args.data or not args.checkpoint:
                raise cli.UserError("--data and --checkpoint are required (or --merge)")
            summary = run(args)
        print(json.dumps(summary, indent=1, sort_keys=True))
        return 0

    return cli.run(go, debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
