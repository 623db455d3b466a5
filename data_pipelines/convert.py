"""Converts a downloaded dataset into one Record file (ArrayRecord, written atomically).

  python -m data_pipelines.convert {invig,guesswhat,refcoco,visdial,coco_det,openimages} \\
      --ann FILE --images DIR --out OUT.arrayrecord [--split S] [--limit N] [--corpus TEXT]
  python -m data_pipelines.convert sa1b --images PATH[,PATH...] --out OUT.arrayrecord \\
      [--shard I --num-shards N] [--sa1b-max-boxes K ...]
  python -m data_pipelines.convert records --ann 'A.arrayrecord,B.arrayrecord' --out OUT.arrayrecord

Examples (layouts and sources in docs/DATASETS.md):
  python -m data_pipelines.convert guesswhat --ann data/guesswhat/guesswhat.train.jsonl.gz \\
      --images data/coco --out data/records/guesswhat_train.arrayrecord
  python -m data_pipelines.convert refcoco --ann data/refer/refcoco/'refs(unc).p' --images data/coco/train2014 \\
      --split train --out data/records/refcoco_train.arrayrecord
  python -m data_pipelines.convert sa1b --images 'data/sa1b/sa_00000*.tar' --num-shards 8 --shard 3 \\
      --out data/records/pool_parts/sa1b-3of8.arrayrecord

`sa1b` reads SA-1B's tar shards or directories of `sa_<id>.{jpg,json}` pairs (data_pipelines/sa1b.py: the
box filters, each a `--sa1b-*` flag); `--shard I --num-shards N` keeps the images whose index is I modulo
N, so N processes convert one set in parallel. `records` concatenates Record files (a comma-separated
list or a glob, in that order): e.g. the shards of a pool into the one file a training mixture or
`configs/evolve_huge.py`'s `selfplay.split` names. `--corpus TEXT` also writes every converted record's
text (request, questions, answers, caption), one line each: what `python -m sinvig_jax.tokenizer
--corpus` trains on.

Bad examples (missing/corrupt image, box outside the image, degenerate box, malformed annotation) are
skipped and counted; the summary at the end lists them by reason. Exit status 1 when nothing converted.
"""

from __future__ import annotations

import argparse
import glob
import itertools
import logging
import os
import sys
import time
from collections.abc import Iterator

from data_pipelines import sa1b
from data_pipelines._common import ConversionStats
from data_pipelines.records import Record, read_records, remove_stale_temps, write_records

DATASETS = ("invig", "guesswhat", "refcoco", "visdial", "coco_det", "openimages", "sa1b", "records")
NO_ANN = ("sa1b",)  # datasets read from --images alone


def split_paths(spec: str) -> list[str]:
    """A comma-separated list of paths, each glob expanded (sorted)."""
    out: list[str] = []
    for part in (p for p in spec.split(",") if p):
        out.extend(sorted(glob.glob(part)) if glob.has_magic(part) else [part])
    return out


def make_reader(args: argparse.Namespace, stats: ConversionStats) -> Iterator[Record]:
    """The reader generator for `args.dataset` (imports only the one needed)."""
    common = {"verify_images": not args.no_verify_images, "stats": stats}
    if args.dataset == "invig":
        from data_pipelines.invig import read_invig
        return read_invig(args.ann, args.images, split=args.split, drop_closing_turn=not args.keep_closing_turn,
                          **common)
    if args.dataset == "guesswhat":
        from data_pipelines.guesswhat import read_guesswhat
        statuses = tuple(args.status.split(","))
        return read_guesswhat(args.ann, args.images, split=args.split, statuses=statuses, **common)
    if args.dataset == "refcoco":
        from data_pipelines.refcoco import read_refcoco
        return read_refcoco(args.ann, args.images, instances_path=args.instances, split=args.split,
                            source=args.source, **common)
    if args.dataset == "visdial":
        from data_pipelines.visdial import read_visdial
        return read_visdial(args.ann, args.images, keep_answer_options=args.answer_options, **common)
    if args.dataset == "coco_det":
        from data_pipelines.detection import read_coco_detection
        return read_coco_detection(args.ann, args.images, include_crowd=args.include_crowd,
                                   source=args.source or "coco_det", **common)
    if args.dataset == "sa1b":
        return sa1b.read_sa1b(split_paths(args.images), filters=sa1b.filters_from_args(args), shard=args.shard,
                              num_shards=args.num_shards, **common)
    if args.dataset == "records":
        return _counted((r for path in split_paths(args.ann) for r in read_records(path)), stats)
    from data_pipelines.detection import read_openimages
    return read_openimages(args.ann, args.images, class_names=args.classes, include_crowd=args.include_crowd,
                           source=args.source or "openimages", **common)


def _counted(records: Iterator[Record], stats: ConversionStats) -> Iterator[Record]:
    for r in records:
        stats.converted += 1
        yield r


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m data_pipelines.convert", description=__doc__.split("\n\n")[0])
    p.add_argument("dataset", choices=DATASETS)
    p.add_argument("--ann", default=None,
                   help="annotation file (see docs/DATASETS.md); records: the record files, comma-separated or a glob")
    p.add_argument("--images", default=None,
                   help="image root directory; sa1b: tar shards / pair directories, comma-separated or globs")
    p.add_argument("--out", required=True, help="output .arrayrecord path")
    p.add_argument("--split", default=None,
                   help="refcoco: which refs to keep (train/val/test/testA/testB); others: stored in meta.split")
    p.add_argument("--limit", type=int, default=None, help="stop after N converted records")
    p.add_argument("--no-verify-images", action="store_true",
                   help="trust image files: read only headers, skip the full decode that catches corrupt files")
    p.add_argument("--source", default=None, help="override Record.source (refcoco: refcoco/refcoco+/refcocog)")
    p.add_argument("--instances", default=None, help="refcoco: instances.json (default: next to the refs file)")
    p.add_argument("--status", default="success", help="guesswhat: comma-separated game statuses to keep")
    p.add_argument("--keep-closing-turn", action="store_true",
                   help="invig: keep a final pair whose question has no '?' (TiO drops it)")
    p.add_argument("--answer-options", action="store_true",
                   help="visdial: keep the 100 answer candidates per round in meta (for R@k evaluation)")
    p.add_argument("--classes", default=None, help="openimages: class-descriptions-boxable.csv (MID -> name)")
    p.add_argument("--include-crowd", action="store_true", help="detection: keep iscrowd / IsGroupOf boxes")
    p.add_argument("--shard", type=int, default=0, help="sa1b: keep the images whose index is SHARD mod --num-shards")
    p.add_argument("--num-shards", type=int, default=1, help="sa1b: processes converting one set in parallel")
    p.add_argument("--corpus", default=None,
                   help="also write the converted records' text (requests, questions, answers, captions) here")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar; rejections only in the summary")
    sa1b.add_filter_flags(p)
    args = p.parse_args(argv)
    if args.dataset not in NO_ANN and not args.ann:
        p.error(f"{args.dataset} needs --ann")
    if args.dataset == "sa1b" and not args.images:
        p.error("sa1b needs --images (tar shards or directories of sa_<id>.jpg/.json pairs)")
    if args.num_shards > 1 and args.dataset != "sa1b":
        p.error("--shard / --num-shards are for sa1b (the other sets convert in one process)")
    return args


def record_text(r: Record) -> list[str]:
    """The lines of a record's text a tokenizer learns from."""
    lines = [r.request, r.caption, *(t for qa in r.turns for t in qa)]
    return [" ".join(x.split()) for x in lines if x and x.strip()]


def with_corpus(records: Iterator[Record], path: str) -> Iterator[Record]:
    """Passes `records` through, writing their text to `path` (atomically, once they are all through)."""
    remove_stale_temps(path)
    tmp = f"{path}.tmp-{os.getpid()}"
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(tmp, "w", encoding="utf-8") as f:
        for r in records:
            f.writelines(line + "\n" for line in record_text(r))
            yield r
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.ERROR if args.quiet else logging.WARNING, format="%(levelname)s %(message)s")
    if not args.quiet:  # per-record warnings would drown the bar; the summary shows examples of each reason
        logging.getLogger("data_pipelines._common").setLevel(logging.ERROR)
    checks = (("--ann", args.ann, False),) if args.dataset != "records" else ()
    checks += (("--images", args.images, True),) if args.dataset != "sa1b" else ()
    for flag, path, isdir in checks:
        if path is not None and not (os.path.isdir(path) if isdir else os.path.isfile(path)):
            print(f"{flag} {path}: no such {'directory' if isdir else 'file'}", file=sys.stderr)
            return 2
    listed = split_paths(args.ann if args.dataset == "records" else args.images or "") \
        if args.dataset in ("records", "sa1b") else []
    missing = [q for q in listed if not os.path.exists(q)]
    if args.dataset in ("records", "sa1b") and (missing or not listed):
        flag = "--ann" if args.dataset == "records" else "--images"
        print(f"{flag} {missing[0] if missing else (args.ann or args.images)}: no such file or directory",
              file=sys.stderr)
        return 2
    stats = ConversionStats()
    try:
        records = make_reader(args, stats)
    except (FileNotFoundError, ValueError) as e:  # e.g. an SA-1B path holding no shard, a bad filter value
        print(str(e), file=sys.stderr)
        return 2
    if args.limit is not None:
        records = itertools.islice(records, args.limit)
    if args.corpus:
        records = with_corpus(records, args.corpus)
    t0 = time.time()
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=args.limit, unit="rec", desc=args.dataset, dynamic_ncols=True)

        def _progress(it):
            try:
                for i, r in enumerate(it):
                    bar.update(1)
                    if i % 64 == 0:
                        bar.set_postfix(rejected=stats.total_rejected, refresh=False)
                    yield r
                bar.set_postfix(rejected=stats.total_rejected)
            finally:
                bar.close()

        records = _progress(records)
    n = write_records(args.out, records)
    print(f"{args.dataset}: wrote {n} records to {args.out} in {time.time() - t0:.1f}s", file=sys.stderr)
    print(stats.summary(), file=sys.stderr)
    if n == 0:
        print("no records converted: check --ann / --images (see docs/DATASETS.md)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
