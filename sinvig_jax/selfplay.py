"""`python -m sinvig_jax.selfplay`: self-play data generation over the unlabeled pool (self-evolution).

    python -m sinvig_jax.selfplay --checkpoint workdirs/tabletop_r0 --data data/tabletop --out data/selfplay_r1
    python -m sinvig_jax.selfplay ... --oracle workdirs/r0_other      # a role from another checkpoint
    python -m sinvig_jax.selfplay ... --num_shards 4 --shard 2         # one of 4 hosts (records 2, 6, 10, ...)
    python -m sinvig_jax.selfplay --out data/selfplay_r1 --merge       # once every shard is done
    python -m sinvig_jax.selfplay --checkpoint workdirs/r0 --out data/selfplay_r1 \\
        --pool sa1b:data/raw/sa1b --pool openimages:BOXES.csv,CLASSES.csv:data/raw/openimages/train \\
        --num_shards 64 --shard $HOST     # streamed from the downloaded files (data_pipelines/pools.py)

The last round's model plays every role on each pool image (boxes only, no request or dialogue): a
target is drawn among the image's boxes, the Oracle states a request for it, the stop predictor, the
Questioner and the Oracle take turns, and the Guesser grounds the final box (`selfplay_engine`). A game
is kept when that box hits the target (IoU > `--min_iou`, the paper's 0.5), and with `--answers_fit`
(beyond the paper) when each answer takes one of the alternatives its question offers, and with
`--dialogue_needed` (beyond the paper) only when the Guesser on the request alone would miss, with the
image's caption by the same model (`--no_caption` to skip). `--oracle_user` (beyond the paper, an
upper bound of the loop) has the world's truthful scripted user state the request and answer instead
of the model's Oracle: what a perfect Oracle would give the next round. Kept games are Records
(`data_pipelines.records`) with source `selfplay_r<round>`, the pool's image, boxes and labels, the
dialogue, and in `meta.selfplay` the IoU, the Guesser's box, the stop probabilities and the
checkpoints of each role.

Output (OUT):
    run.json                 the settings that define the data; a resume with other settings is refused
    pool_counts.json         a streamed pool's images per unit (tar shard, directory, CSV)
    parts/<name>-sSSSofNNN-cCCCCC.arrayrecord   the kept games of one chunk of one shard
    parts/<name>-sSSSofNNN-cCCCCC.json          that chunk's counts (games, kept, turns, ...)
    <name>.arrayrecord       every shard's kept games (the merge; at the end of a run with one shard)
    summary.json             the counts over every chunk written so far
    logs/sSSS/metrics.jsonl, logs/sSSS/tensorboard/   per-chunk metrics of each shard

The pool is a record file or, streamed without converting them first, SA-1B tar shards / directories
and OpenImages box CSVs (`--pool SPEC`, repeatable; data_pipelines/pools.py). Every image has a stable
index (the file order; SA-1B's sorted units and ids; the sorted CSV's ImageIDs), which the sharding and
the resume below rely on; the next chunk's images are read while one plays, so memory holds two chunks.
A streamed source's images are counted once per OUT (`pool_counts.json`); images it cannot read or that
keep no box under the SA-1B filters (`--sa1b_*`, data_pipelines/sa1b.py) are counted by reason in
each chunk's `pool_rejected_<reason>`.

Each chunk is played, then published atomically (records, then counts); a restarted run skips the
chunks whose records exist, so a crash loses at most the chunk in flight. A chunk's targets depend only
on `--seed` and the pool index, so the same settings give the same games whatever the sharding. The
merged file is what a training round mixes in: `--config.data.mixture.<name>=1.0` with the file in
`data.dir`.
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures
import itertools
import json
import logging
import os
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from data_pipelines import pools, sa1b
from data_pipelines import records as rec_lib
from data_pipelines._common import MISSING_IMAGE
from sinvig_jax import chunked, cli
from sinvig_jax.answer_words import answer_fits
from sinvig_jax.boxes import box_iou
from sinvig_jax.checkpoint import WEIGHTS

log = logging.getLogger("sinvig_jax.selfplay")

SUMMARY_FILE = "summary.json"
POOL_COUNTS_FILE = "pool_counts.json"  # images per unit of a streamed pool, counted once per OUT
ROLES = ("questioner", "guesser", "oracle", "stopper", "captioner")


class SelfPlayError(ValueError):
    """Settings or an output directory that self-play cannot go on with; the message says why."""


# -- the data of one game ---------------------------------------------------------------------------


def game_targets(n_boxes: int, pool_index: int, seed: int, games_per_image: int) -> list[int]:
    """The target boxes of one pool image's games: distinct, drawn by (seed, pool index) alone."""
    if n_boxes <= 0:
        return []
    order = np.random.default_rng((int(seed), int(pool_index))).permutation(n_boxes)
    return [int(t) for t in order[:games_per_image]]


def kept_record(pool: rec_lib.Record, pool_index: int, result, *, round_: int, caption: str,
                roles: dict[str, str], pool_name: str) -> rec_lib.Record:
    """The training Record of one successful game."""
    return rec_lib.Record(
        image=pool.image, width=pool.width, height=pool.height,
        image_id=f"{pool.image_id}-t{result.target_index}", boxes=pool.boxes, labels=list(pool.labels),
        target=result.target_index, request=result.request, turns=list(result.turns), caption=caption,
        source=f"selfplay_r{round_}",
        meta={"selfplay": {"round": int(round_), "iou": round(float(result.iou), 4),
                           "box": [round(float(v), 2) for v in result.box],
                           "stop_probs": [round(float(p), 4) for p in result.stop_probs],
                           "stopped_by": result.stopped_by, "roles": roles},
              "pool": {"file": pool_name, "index": int(pool_index), "image_id": pool.image_id,
                       "source": pool.source}})


def play_chunk(engine, captioner, pool: Sequence[rec_lib.Record], indices: Sequence[int], settings: dict[str, Any],
               roles: dict[str, str]) -> tuple[list[rec_lib.Record], dict[str, Any]]:
    """Plays the games of the pool records `indices` (one `engine.play` call, batched across them) and
    returns the kept games' Records and the chunk's counts."""
    from sinvig_jax.agent import prepare_image
    from sinvig_jax.selfplay_engine import GameSpec, answerer_from_users

    t0 = time.perf_counter()
    counts = {"records": len(indices), "invalid_records": 0, "no_boxes": 0, "games": 0, "kept": 0,
              "rejected_outputs": 0, "turns": 0, "kept_turns": 0, "stopped_by_predictor": 0, "iou_sum": 0.0}
    games, owners = [], []
    users_of: list[tuple[rec_lib.Record, int, int]] = []  # (record, target, pool index) per game
    for rec, i in zip(pool, indices, strict=True):
        try:
            rec.validate()
        except rec_lib.InvalidRecordError as e:
            if not settings["skip_invalid"]:
                raise rec_lib.InvalidRecordError(f"pool record {i}: {e} (--skip_invalid skips such records)") from e
            log.warning("skipping pool record %d: %s", i, e)
            counts["invalid_records"] += 1
            continue
        targets = game_targets(len(rec.boxes), i, settings["seed"], settings["games_per_image"])
        if not targets:
            counts["no_boxes"] += 1
            continue
        image = prepare_image(rec.image)  # decoded once: the image's games (and its caption) share it
        for t in targets:
            games.append(GameSpec(image=image, target_box=rec.boxes[t], image_id=rec.image_id, target_index=t))
            owners.append((rec, i, image))
            users_of.append((rec, t, i))
    if settings.get("oracle_user") and games:  # the world's truthful user states the request and answers
        users = scripted_pool_users(users_of, settings["seed"])
        for g, u in zip(games, users, strict=True):
            g.request = u.request()
        results = engine.play(games, answer_fn=answerer_from_users(users))
    else:
        results = engine.play(games) if games else []
    kept = [(r, o) for r, o in zip(results, owners, strict=True) if r.iou > settings["min_iou"]]
    if settings.get("answers_fit"):  # every answer must take one of the alternatives its question offers
        hits = len(kept)
        kept = [(r, o) for r, o in kept if all(answer_fits(q, a) for q, a in r.turns)]
        counts["unfit_answers"] = hits - len(kept)
    if settings.get("dialogue_needed") and kept:  # the Guesser on the request alone must miss
        hits = len(kept)
        alone = engine.guesser.ground_batch([o[2] for _, o in kept], [r.request for r, _ in kept],
                                            [[] for _ in kept])
        ious = box_iou(np.asarray(alone, np.float32), np.stack([np.asarray(r.target_box, np.float32) for r, _ in kept]))
        kept = [k for k, iou in zip(kept, ious, strict=True) if k[0].num_turns and iou <= settings["min_iou"]]
        counts["dialogue_not_needed"] = hits - len(kept)
    captions: dict[int, str] = {}
    if kept and captioner is not None:
        first = {i: image for _, (_, i, image) in kept}  # one caption per image with a kept game
        captions = dict(zip(first, captioner.caption_batch(list(first.values())), strict=True))
    out = []
    for r, (rec, i, _) in kept:
        record = kept_record(rec, i, r, round_=settings["round"], caption=captions.get(i, ""), roles=roles,
                             pool_name=settings["pool_name"])
        try:  # a model's text can still be unusable (e.g. an empty request): counted, not trained on
            record.validate(require_dialogue=True, check_image=False)
        except rec_lib.InvalidRecordError as e:
            log.warning("dropping a kept game: %s", e)
            counts["rejected_outputs"] += 1
            continue
        out.append(record)
        counts["kept_turns"] += r.num_turns
    counts.update(games=len(results), kept=len(out), turns=sum(r.num_turns for r in results),
                  stopped_by_predictor=sum(r.stopped_by == "predictor" for r in results),
                  iou_sum=float(sum(r.iou for r in results)), seconds=time.perf_counter() - t0)
    return out, counts


def scripted_pool_users(games: Sequence[tuple[rec_lib.Record, int, int]], seed: int) -> list[Any]:
    """The pool records' world's scripted user of each (record, target, pool index) game
    (`worlds.user_world(...).pool_users`): truthful, seeded by (seed, pool index, target)."""
    from sinvig_jax.evaluators import SectionUnavailable, worlds

    records = [g[0] for g in games]
    world = worlds.user_world(records)
    if not hasattr(world, "pool_users"):
        raise SelfPlayError(f"--oracle_user: the pool's world ({world.__name__}) has no scripted pool users")
    try:
        return world.pool_users(records, [g[1] for g in games], [g[2] for g in games], seed)
    except SectionUnavailable as e:
        raise SelfPlayError(f"--oracle_user: {e}") from e


# -- files ------------------------------------------------------------------------------------------


def part_stem(out: str, name: str, shard: int, num_shards: int, chunk: int) -> str:
    return chunked.part_stem(out, name, shard, num_shards, chunk)


def summarize_parts(out: str) -> dict[str, Any]:
    """The counts over every published chunk of OUT (all shards), and OUT/summary.json."""
    run, chunks, total = chunked.sum_parts(out)
    games = total.get("games", 0)
    s = {"name": run["name"], "chunks_done": chunks, "chunks_total": run["chunks_total"], **total,
         "keep_rate": total.get("kept", 0) / games if games else 0.0,
         "mean_turns": total.get("turns", 0) / games if games else 0.0,
         "mean_kept_turns": total.get("kept_turns", 0) / total["kept"] if total.get("kept") else 0.0,
         "mean_iou": total.get("iou_sum", 0.0) / games if games else 0.0,
         "stopped_by_predictor": total.get("stopped_by_predictor", 0) / games if games else 0.0}
    s.pop("iou_sum", None)
    chunked.write_json(os.path.join(out, SUMMARY_FILE), s)
    return s


def merge(out: str) -> tuple[str, int]:
    """Writes OUT/<name>.arrayrecord from every chunk of every shard (shard-major, chunk order), once all
    are published; raises SelfPlayError naming the missing ones otherwise."""
    return chunked.merge(out, SelfPlayError)


# -- the run ----------------------------------------------------------------------------------------


def load_roles(args) -> tuple[dict[str, Any], dict[str, str]]:
    """One Agent per distinct checkpoint among the roles; {role: agent}, {role: 'dir@step'}."""
    from sinvig_jax.agent import Agent

    dirs = {r: getattr(args, r) or args.checkpoint for r in ROLES}
    if not all(dirs.values()):
        raise SelfPlayError("--checkpoint (or a checkpoint for every role) is required")
    options = {k: v for k, v in {"beam_size": args.beam_size, "stop_threshold": args.stop_threshold,
                                 "max_turns": args.max_turns}.items() if v is not None}
    loaded: dict[str, Any] = {}
    for d in dict.fromkeys(dirs.values()):
        loaded[d] = Agent.load(d, tokenizer_path=args.tokenizer, weights=args.weights, max_batch=args.max_batch,
                               devices=args.devices, **options)
    agents = {r: loaded[d] for r, d in dirs.items()}
    return agents, {r: a.name for r, a in agents.items()}


def run(args) -> dict[str, Any]:
    if not 0 <= args.shard < args.num_shards:
        raise SelfPlayError(f"--shard {args.shard} is not in [0, --num_shards {args.num_shards})")
    if args.games_per_image < 1 or args.chunk < 1:
        raise SelfPlayError("--games_per_image and --chunk must be at least 1")
    pool = open_pool(args)
    try:
        return _run(args, pool)
    finally:
        pool.close()


def open_pool(args) -> pools.Pool:
    """The pool of `--pool` SPECs (data_pipelines/pools.py), or of --data/--split's record file. The images
    a streamed source holds are counted once per OUT (OUT/pool_counts.json); a rerun with the same files
    reads the counts back."""
    specs = args.pool or [os.path.join(args.data or "", f"{args.split}.arrayrecord")]
    counts_path = os.path.join(args.out, POOL_COUNTS_FILE)
    counts: dict[str, int] = {}
    if os.path.exists(counts_path):
        try:
            with open(counts_path, encoding="utf-8") as f:
                counts = {str(k): int(v) for k, v in json.load(f).items()}
        except (OSError, ValueError, AttributeError) as e:
            raise SelfPlayError(f"{counts_path} does not read ({e}); delete it to count the pool again") from e
    pool = pools.open_pool(specs, filters=sa1b.filters_from_args(args), include_crowd=args.include_crowd,
                           verify_images=not args.no_verify_images, counts=counts)
    if not isinstance(pool, pools.RecordFilePool):
        t0 = time.perf_counter()
        found = pool.unit_counts()
        if found != counts:
            os.makedirs(args.out, exist_ok=True)
            chunked.write_json(counts_path, found)
            log.info("pool %s: %d images in %d units, counted in %.1f s", pool.name, len(pool), len(found),
                     time.perf_counter() - t0)
    return pool


def _run(args, pool: pools.Pool) -> dict[str, Any]:
    from tqdm import tqdm

    from sinvig_jax.metric_writers import MetricWriter
    from sinvig_jax.selfplay_engine import SelfPlayEngine

    n_pool = len(pool) if args.max_records is None else min(len(pool), args.max_records)
    agents, roles = load_roles(args)
    engine = SelfPlayEngine(agents["questioner"], guesser=agents["guesser"], oracle=agents["oracle"],
                            stopper=agents["stopper"])
    name = args.name or f"selfplay_r{args.round}"
    settings = {"name": name, "round": args.round, "pool_name": pool.name, "seed": args.seed,
                "games_per_image": args.games_per_image, "min_iou": args.min_iou, "skip_invalid": args.skip_invalid}
    if args.answers_fit:  # in the run's identity only when on: earlier runs resume as they were
        settings["answers_fit"] = True
    if args.dialogue_needed:
        settings["dialogue_needed"] = True
    if args.oracle_user:
        settings["oracle_user"] = True
        roles["oracle"] = "the world's scripted user"
    defining = {k: v for k, v in settings.items() if k != "skip_invalid"}  # skipping may change on a resume
    run_info = {**defining, "pool_records": n_pool, "pool_sha256": pool.fingerprint(),
                "chunk": args.chunk, "num_shards": args.num_shards, "roles": roles, "caption": not args.no_caption,
                "max_turns": engine.max_turns, "stop_threshold": engine.stop_threshold,
                "beam_size": agents["questioner"].beam_size,
                "chunks_total": chunked.chunks_total(n_pool, args.num_shards, args.chunk)}
    if not isinstance(pool, pools.RecordFilePool):  # a record file's run.json stays as it always was
        run_info["pool"] = pool.describe()
    chunked.check_run(args.out, run_info, SelfPlayError)
    chunks = chunked.shard_chunks(n_pool, args.shard, args.num_shards, args.chunk)
    todo = [c for c in range(len(chunks))
            if not os.path.exists(part_stem(args.out, name, args.shard, args.num_shards, c) + ".arrayrecord")]
    log.info("shard %d/%d: %d pool records in %d chunks, %d already done", args.shard, args.num_shards,
             sum(map(len, chunks)), len(chunks), len(chunks) - len(todo))
    writer = MetricWriter(os.path.join(args.out, "logs", f"s{args.shard:03d}"))
    bar = tqdm(total=sum(len(chunks[c]) for c in todo), unit="image", disable=args.no_progress, desc="self-play")
    played = kept = 0
    before = 0  # games of this shard's chunks done by earlier runs: the metrics' step counts every game
    for c in sorted(set(range(len(chunks))) - set(todo)):
        with open(part_stem(args.out, name, args.shard, args.num_shards, c) + ".json") as f:
            before += json.load(f)["games"]
    t0 = time.perf_counter()
    # the pool streams in index order; the next chunk's images are read while this one plays
    stream = pool.read(i for c in todo for i in chunks[c])
    prefetch = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="pool")
    take = lambda n: list(itertools.islice(stream, n))  # noqa: E731
    ahead = prefetch.submit(take, len(chunks[todo[0]])) if todo else None
    streamed = not isinstance(pool, pools.RecordFilePool)
    try:
        for j, c in enumerate(todo):
            idx = chunks[c]
            items = ahead.result()
            if [it[0] for it in items] != idx:
                raise SelfPlayError(f"pool {pool.name}: chunk {c} read images {[it[0] for it in items][:4]}..., "
                                    f"expected {idx[:4]}... (the pool's files changed under the run?)")
            ahead = prefetch.submit(take, len(chunks[todo[j + 1]])) if j + 1 < len(todo) else None
            rejected = collections.Counter(reason for _, rec, reason, _ in items if rec is None)
            if j == 0 and rejected.get(MISSING_IMAGE, 0) == len(items):
                example = next(msg for _, rec, _, msg in items if rec is None)
                raise SelfPlayError(f"pool {pool.name}: not one image of chunk {c} ({len(items)} images) was found, "
                                    f"e.g. {example}: check the image paths of --pool")
            good = [(i, rec) for i, rec, _, _ in items if rec is not None]
            records, counts = play_chunk(engine, None if args.no_caption else agents["captioner"],
                                         [rec for _, rec in good], [i for i, _ in good], settings, roles)
            if streamed:  # images the source could not read or left without boxes, by reason
                counts["records"] = len(items)
                counts["pool_rejected"] = sum(rejected.values())
                counts.update({f"pool_rejected_{k}": v for k, v in sorted(rejected.items())})
            chunked.publish(part_stem(args.out, name, args.shard, args.num_shards, c), counts, records)
            played, kept = played + counts["games"], kept + counts["kept"]
            games = max(counts["games"], 1)
            writer.write(before + played, {"selfplay/keep_rate": counts["kept"] / games,
                                  "selfplay/mean_turns": counts["turns"] / games,
                                  "selfplay/mean_iou": counts["iou_sum"] / games,
                                  "selfplay/games_per_s": counts["games"] / max(counts["seconds"], 1e-9),
                                  "selfplay/kept_total": kept})
            bar.update(len(idx))
            bar.set_postfix(kept=f"{kept}/{played}")
    finally:
        prefetch.shutdown(wait=True, cancel_futures=True)
        stream.close()
        bar.close()
        writer.close()
    summary = summarize_parts(args.out)
    summary["this_run"] = {"games": played, "kept": kept, "seconds": round(time.perf_counter() - t0, 2)}
    if args.num_shards == 1 and summary["chunks_done"] == summary["chunks_total"]:
        path, n = merge(args.out)
        summary["merged"] = {"path": path, "records": n}
    return summary


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sinvig_jax.selfplay", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="output directory (resumed when it holds this run)")
    p.add_argument("--merge", action="store_true", help="only merge OUT's finished shards into OUT/<name>.arrayrecord")
    p.add_argument("--checkpoint", help="the model of every role (a train workdir)")
    for r in ROLES:
        p.add_argument(f"--{r}", default=None, help=f"the {r}'s checkpoint instead (default: --checkpoint)")
    p.add_argument("--weights", default="auto", choices=WEIGHTS)
    p.add_argument("--tokenizer", default=None, help="tokenizer model (default: the checkpoint config's)")
    p.add_argument("--data", help="data directory holding <split>.arrayrecord")
    p.add_argument("--split", default="unlabeled")
    p.add_argument("--pool", action="append", default=None, metavar="SPEC",
                   help="the pool instead of --data/--split: a record file, sa1b:PATH[,PATH...] or "
                        "openimages:CSV[,CLASSES]:IMAGE_ROOT (data_pipelines/pools.py), streamed; repeat the flag "
                        "to play on several, one after the other")
    p.add_argument("--include_crowd", action="store_true", help="openimages pools: keep IsGroupOf boxes")
    p.add_argument("--no_verify_images", action="store_true",
                   help="streamed pools: read image headers only, skip the full decode that rejects corrupt files")
    p.add_argument("--max_records", type=int, default=None, help="the first N pool records only")
    p.add_argument("--round", type=int, default=1, help="the round the data is for: source selfplay_r<round>")
    p.add_argument("--name", default=None, help="the merged file's name (default selfplay_r<round>)")
    p.add_argument("--games_per_image", type=int, default=1, help="games per pool image, on distinct targets")
    p.add_argument("--min_iou", type=float, default=0.5, help="keep games whose final box has IoU above this")
    p.add_argument("--answers_fit", action="store_true",
                   help="keep a hit game only if each answer takes one of the alternatives its question offers "
                        "('top or bottom?' answered 'the one on the right.' drops it; answer_words.answer_fits)")
    p.add_argument("--dialogue_needed", action="store_true",
                   help="beyond the paper: keep a hit game only if it has a turn and the Guesser, given its request "
                        "alone, misses the target (games the request already grounds teach nothing about answers)")
    p.add_argument("--oracle_user", action="store_true",
                   help="beyond the paper, an upper bound: the pool's world's truthful scripted user (the pool "
                        "records' scene graphs) states each request and answers in place of the model's Oracle")
    p.add_argument("--chunk", type=int, default=256, help="pool records per published chunk")
    p.add_argument("--num_shards", type=int, default=1, help="hosts sharing the pool")
    p.add_argument("--shard", type=int, default=0, help="this host's shard (e.g. its process index)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max_batch", type=int, default=64, help="rows per model call")
    p.add_argument("--devices", default="1",
                   help="this process's devices that share each model call's rows (data parallel, the weights on "
                        "each): a count or 'all' (a host's accelerators); --max_batch must be a multiple of it")
    p.add_argument("--beam_size", type=int, default=None)
    p.add_argument("--max_turns", type=int, default=None)
    p.add_argument("--stop_threshold", type=float, default=None)
    p.add_argument("--no_caption", action="store_true", help="do not caption the kept games' images")
    p.add_argument("--skip_invalid", action="store_true", help="skip (and count) pool records that do not validate")
    sa1b.add_filter_flags(p, prefix="--sa1b_", sep="_")
    p.add_argument("--no_progress", action="store_true")
    cli.add_debug_flag(p)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")

    def main_() -> None:
        if args.merge:
            path, n = merge(args.out)
            summary = {**summarize_parts(args.out), "merged": {"path": path, "records": n}}
        else:
            summary = run(args)
        print(json.dumps(summary, indent=1, sort_keys=True))

    return cli.run(main_, debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
