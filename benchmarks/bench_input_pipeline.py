"""Input pipeline throughput (examples/s) with 0 (in-process), 1 and 2 grain worker processes.

Uses data/tabletop/train.arrayrecord (+ tokenizer.model) when present, otherwise a few hundred
tabletop-like records drawn with Pillow (96 px scenes of 3-7 coloured shapes, 0-5 Q/A turns):

  python -m benchmarks.bench_input_pipeline [--records 400] [--seconds 8] [--workers 0 1 2]
  python -m benchmarks.bench_input_pipeline --config configs/tabletop_tiny.py [--config.k=v ...]

--config measures a training config's own pipeline (its mixture, tasks, region targets, length buckets,
image size) on its data.dir instead of the default one-source config below.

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


def main(argv=None) -> int:
    argv, overrides = config_lib.split_config_args(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=None, help="configs/X.py[:arg]: that config's pipeline on its data.dir")
    p.add_argument("--records", type=int, default=400)
    p.add_argument("--seconds", type=float, default=8.0)
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    a = p.parse_args(argv)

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
        print("| workers | examples/s | ms / batch of 32 | start-up s |")
        print("|---|---|---|---|")
        for w in a.workers:
            rate, startup = measure(config, tok, w, a.seconds)
            print(f"| {w} | {rate:.0f} | {1000 * 32 / rate:.1f} | {startup:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    raise SystemExit(main())
