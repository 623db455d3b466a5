"""Chunked, sharded, resumable record generation: the file layout `selfplay` and `polish` share.

Output directory OUT:
    run.json                                       the settings that define the data (a resume must match)
    parts/<name>-sSSSofNNN-cCCCCC.json             one chunk's counts
    parts/<name>-sSSSofNNN-cCCCCC.arrayrecord      one chunk's records (written last: the chunk is done)
    <name>.arrayrecord                             every chunk of every shard, merged in shard-major order

Shard s of N owns input records s, s + N, s + 2N, ... in chunks of `chunk`; a chunk is published
atomically (counts, then records), so a restarted run redoes at most the chunk in flight, and the same
settings give the same output whatever the sharding.
"""

from __future__ import annotations

import glob
import json
import os
from collections.abc import Callable, Iterator
from typing import Any

from data_pipelines import records as rec_lib

RUN_FILE, PARTS_DIR = "run.json", "parts"


class ChunkedRunError(ValueError):
    """An output directory that a chunked run cannot go on with; the message says why."""


def write_json(path: str, obj: Any) -> None:
    """Writes `obj` as JSON atomically (temp file, fsync, rename)."""
    rec_lib.remove_stale_temps(path)  # a killed writer's temp file of it
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def part_stem(out: str, name: str, shard: int, num_shards: int, chunk: int) -> str:
    return os.path.join(out, PARTS_DIR, f"{name}-s{shard:03d}of{num_shards:03d}-c{chunk:06d}")


def shard_chunks(n_records: int, shard: int, num_shards: int, chunk: int) -> list[list[int]]:
    """The input indices of each chunk of one shard: records shard, shard + num_shards, ... in chunks."""
    if not 0 <= shard < num_shards:
        raise ChunkedRunError(f"--shard {shard} is not in [0, --num_shards {num_shards})")
    if chunk < 1:
        raise ChunkedRunError(f"--chunk must be at least 1, got {chunk}")
    mine = list(range(shard, n_records, num_shards))
    return [mine[s:s + chunk] for s in range(0, len(mine), chunk)]


def chunks_total(n_records: int, num_shards: int, chunk: int) -> int:
    return sum(len(shard_chunks(n_records, s, num_shards, chunk)) for s in range(num_shards))


def check_run(out: str, run: dict[str, Any], error: type[Exception] = ChunkedRunError) -> None:
    """Writes OUT/run.json, or checks that an existing one has the same settings (names the others)."""
    path = os.path.join(out, RUN_FILE)
    if os.path.exists(path):
        with open(path, encoding="utf-8") as f:
            old = json.load(f)
        run = json.loads(json.dumps(run))  # tuples -> lists, as they were stored
        diff = sorted(k for k in set(old) | set(run) if old.get(k) != run.get(k))
        if diff:
            raise error(f"{path} was written with other settings: "
                        + "; ".join(f"{k}: {old.get(k)!r} there, {run.get(k)!r} now" for k in diff)
                        + ". Use another --out, or the same settings to resume.")
    else:
        os.makedirs(out, exist_ok=True)
        write_json(path, run)
    os.makedirs(os.path.join(out, PARTS_DIR), exist_ok=True)


def load_run(out: str, error: type[Exception] = ChunkedRunError) -> dict[str, Any]:
    path = os.path.join(out, RUN_FILE)
    if not os.path.exists(path):
        raise error(f"{out} holds no run ({RUN_FILE} missing)")
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def is_done(stem: str) -> bool:
    return os.path.exists(stem + ".arrayrecord")


def publish(stem: str, counts: dict[str, Any], records) -> int:
    """One chunk: counts first, then records (the chunk is done once its records exist)."""
    write_json(stem + ".json", counts)
    return rec_lib.write_records(stem + ".arrayrecord", records)


def sum_parts(out: str) -> tuple[dict[str, Any], int, dict[str, float]]:
    """(run settings, published chunks, the sum of every published chunk's numeric counts) over all shards."""
    run = load_run(out)
    total: dict[str, float] = {}
    chunks = 0
    for p in sorted(glob.glob(os.path.join(out, PARTS_DIR, f"{run['name']}-s*.json"))):
        if not is_done(p[:-len(".json")]):
            continue  # counts of a chunk whose records were never published: it will be redone
        with open(p, encoding="utf-8") as f:
            for k, v in json.load(f).items():
                if isinstance(v, (int, float)):
                    total[k] = total.get(k, 0) + v
        chunks += 1
    return run, chunks, total


def all_stems(out: str, run: dict[str, Any]) -> list[str]:
    n, n_records = int(run["num_shards"]), int(run.get("input_records", run.get("pool_records", 0)))
    return [part_stem(out, run["name"], s, n, c) for s in range(n)
            for c in range(len(shard_chunks(n_records, s, n, run["chunk"])))]


def merge(out: str, error: type[Exception] = ChunkedRunError,
          transform: Callable[[Iterator[rec_lib.Record]], Iterator[rec_lib.Record]] | None = None) -> tuple[str, int]:
    """Writes OUT/<name>.arrayrecord from every chunk of every shard (shard-major, chunk order), once all
    are published; raises `error` naming the missing ones otherwise."""
    run = load_run(out, error)
    stems = all_stems(out, run)
    missing = [os.path.basename(s) for s in stems if not is_done(s)]
    if missing:
        raise error(f"cannot merge {out}: {len(missing)} of {len(stems)} chunks are not done yet "
                    f"({', '.join(missing[:5])}{', ...' if len(missing) > 5 else ''}); run the shards first")

    def every() -> Iterator[rec_lib.Record]:
        for s in stems:
            yield from rec_lib.read_records(s + ".arrayrecord")

    target = os.path.join(out, f"{run['name']}.arrayrecord")
    return target, rec_lib.write_records(target, transform(every()) if transform else every())
