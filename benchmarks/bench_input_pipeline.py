"""Input pipeline throughput (examples/s) with 0 (in-process), 1 and 2 grain worker processes.

Uses data/tabletop/train.arrayrecord (+ tokenizer.model) when present, otherwise a few hundred
tabletop-like records drawn with Pillow (96 px scenes of 3-7 coloured shapes, 0-5 Q/A turns):

  python -m benchmarks.bench_input_pipeline [--records 400] [--seconds 8] [--workers 0 1 2] [--tfds]
  python -m benchmarks.bench_input_pipeline --config configs/tabletop_tiny.py [--config.k=v ...]

--config measures a training config's own pipeline (its mixture, tasks, region targets, length buckets,
image size) on its data.dir instead of the default one-source config below.

--tfds also prepares the one-source config's record file as a TFDS dataset in a temporary dir
(data_pipelines.tfds_records) and measures, in the same process, both readers' records/s (Records
decoded in a random order) and the pipeline's examples/s with the `tfds:` key beside the file's.

Prints one markdown row per worker count. The trainer consumes ~300-1000 examples/s on a 2-core box.
"""

from __future__ import annotations

import argparse
import os
import random
import sys
import tempfile
import time

import numpy as np
from PIL import Image, ImageDraw

from data_pipelines import records as rec_lib
from sinvig_jax import config_lib
from sinvig_jax import input_pipeline as ip
from sinvig_jax.tokenizer import Tokenizer

COLOURS = {"red": (210, 40, 40), "green": (40, 170, 60), "blue": (40, 70, 210), "yellow": (230, 210, 40)}
SHAPES = ("cup", "ball", "box", "bowl")


def synthetic_records(n: int, size: int = 96, seed: int = 0) -> list[rec_lib.Record]:
    rng = random.Random(seed)
    out = []
    for i in range(n):
        img = Image.new("RGB", (size, size), (235, 225, 205))
        draw = ImageDraw.Draw(img)
        boxes, labels = [], []
        for _ in range(rng.randint(3, 7)):
            w, h = rng.randint(12, 28), rng.randint(12, 28)
            x, y = rng.randint(0, size - w), rng.randint(0, size - h)
            colour, shape = rng.choice(list(COLOURS)), rng.choice(SHAPES)
            (draw.ellipse if shape in ("ball", "bowl") else draw.rectangle)((x, y, x + w, y + h), fill=COLOURS[colour])
            boxes.append([x, y, x + w, y + h])
            labels.append(f"{colour} {shape}")
        t = rng.randrange(len(boxes))
        turns = [(f"do you mean the {rng.choice(list(COLOURS))} one", rng.choice(["yes", "no", "the left one"]))
                 for _ in range(rng.randint(0, 5))]
        out.append(rec_lib.Record(
            image=rec_lib.encode_image(img), width=size, height=size, image_id=str(i), boxes=boxes, labels=labels,
            target=t, request=f"give me the {labels[t].split()[1]}", turns=turns,
            caption="a table with " + ", ".join(labels), source="bench"))
    return out


def config_for(data_dir: str):
    from configs import common

    c = common.base_config()
    try:
        from sinvig_jax.models.sizes import get_model_config

        c.model = get_model_config("tabletop_tiny")
    except ImportError:
        import ml_collections

        c.model = ml_collections.ConfigDict({"image_size": 64, "max_enc_text_len": 96, "max_dec_len": 32})
    c.data.dir = data_dir
    c.data.mixture = {"train": 1.0}
    c.data.batch_size = 32
    return c


def measure(config, tok, workers: int, seconds: float) -> tuple[float, float]:
    config.data.num_workers = workers
    t0 = time.perf_counter()
    it = ip.make_train_iterator(config, tok, process_index=0, process_count=1)
    next(it)  # start-up: worker spawn, first reads
    startup = time.perf_counter() - t0
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        n += len(next(it)["task_id"])
    rate = n / (time.perf_counter() - t0)
    it.close()
    return rate, startup


def read_rate(reader, seconds: float) -> float:
    """Records decoded per second, in a fixed random order."""
    order = np.random.default_rng(0).permutation(len(reader))
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        reader[int(order[n % len(order)])]
        n += 1
    return n / (time.perf_counter() - t0)


def tfds_config(config, tmp: str):
    """`config`'s one record file prepared as a TFDS dataset under tmp; the config reading it instead."""
    from data_pipelines import tfds_records

    (stem,) = dict(config.data.mixture)
    t0 = time.perf_counter()
    tfds_records.prepare([os.path.join(config.data.dir, f"{stem}.arrayrecord")], os.path.join(tmp, "tfds"), stem)
    print(f"prepared {stem} as TFDS in {time.perf_counter() - t0:.1f} s")
    c = config.copy_and_resolve_references()
    c.data.mixture = {f"tfds:{tfds_records.BUILDER_NAME}/{stem}:{stem}": 1.0}
    c.data.tfds_data_dir = os.path.join(tmp, "tfds")
    return c


def main(argv=None) -> int:
    argv, overrides = config_lib.split_config_args(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=None, help="configs/X.py[:arg]: that config's pipeline on its data.dir")
    p.add_argument("--records", type=int, default=400)
    p.add_argument("--seconds", type=float, default=8.0)
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--tfds", action="store_true", help="also read the file as a prepared TFDS dataset")
    a = p.parse_args(argv)
    if a.tfds and a.config:
        p.error("--tfds measures the one-source config, not --config")

    real = "data/tabletop"
    with tempfile.TemporaryDirectory() as tmp:
        if a.config:
            config = config_lib.config_from_cli(a.config, overrides)
            tok, what = Tokenizer.load(config.tokenizer.path), f"{a.config} on {config.data.dir}"
        elif all(os.path.exists(os.path.join(real, f)) for f in ("train.arrayrecord", "tokenizer.model")):
            config, what = config_for(real), "data/tabletop/train"
            tok = Tokenizer.load(os.path.join(real, "tokenizer.model"))
        else:
            recs = synthetic_records(a.records)
            rec_lib.write_records(os.path.join(tmp, "train.arrayrecord"), recs)
            text = [r.request for r in recs] + [r.caption for r in recs] + [s for r in recs for t in r.turns for s in t]
            tok = Tokenizer.train(text, os.path.join(tmp, "tok.model"), vocab_size=1536)
            config, what = config_for(tmp), f"synthetic x{a.records}"
        m = config.model
        print(f"data: {what}; image {m.image_size}px, enc {m.max_enc_text_len}, dec {m.max_dec_len}, "
              f"batch {config.data.batch_size}; {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}")
        configs = {"file": config}
        if a.tfds:
            from data_pipelines import tfds_records

            configs["tfds"] = tfds_config(config, tmp)
            (stem,), (key,) = dict(config.data.mixture), dict(configs["tfds"].data.mixture)
            readers = {"file": rec_lib.RecordReader(os.path.join(config.data.dir, f"{stem}.arrayrecord")),
                       "tfds": tfds_records.TfdsRecords(key, configs["tfds"].data.tfds_data_dir)}
            print("| reader | records/s |")
            print("|---|---|")
            for name, reader in readers.items():
                print(f"| {name} | {read_rate(reader, a.seconds):.0f} |", flush=True)
                reader.close()
        col = "| source " if a.tfds else ""  # a column only when there are two
        print(f"{col}| workers | examples/s | ms / batch of 32 | start-up s |")
        print("|---" * (4 + bool(col)) + "|")
        for w in a.workers:
            for name, c in configs.items():
                rate, startup = measure(c, tok, w, a.seconds)
                row = f"| {name} " if col else ""
                print(f"{row}| {w} | {rate:.0f} | {1000 * 32 / rate:.1f} | {startup:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    raise SystemExit(main())
