"""The training batches' shapes under a config's length buckets: how often each (encoder, decoder) text
width comes up, and the mean width. Each shape is one compile of the train step, so this is how to
choose `data.length_buckets`, `data.dec_length_buckets` and `data.batch_shapes` for a dataset without
training (the input pipeline alone, in-process, no JAX).

  python -m benchmarks.batch_shapes --batches 600
  python -m benchmarks.batch_shapes --batches 600 --config.data.batch_shapes="()"   # every pair of sizes
"""

from __future__ import annotations

import argparse
import collections
import sys

from sinvig_jax import config_lib, input_pipeline
from sinvig_jax.tokenizer import Tokenizer


def shape_counts(config, batches: int) -> collections.Counter:
    """{(encoder width, decoder width): number of batches} over the first `batches` training batches."""
    it = input_pipeline.make_train_iterator(config, Tokenizer.load(config.tokenizer.path),
                                            process_index=0, process_count=1)
    counts: collections.Counter = collections.Counter()
    try:
        for _ in range(batches):
            b = next(it)
            counts[(b["enc_tokens"].shape[1], b["dec_targets"].shape[1])] += 1
    finally:
        it.close()
    return counts


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/tabletop_tiny.py")
    p.add_argument("--batches", type=int, default=600)
    rest, overrides = config_lib.split_config_args(argv)
    a = p.parse_args(rest)
    if a.batches <= 0:
        p.error("--batches must be > 0")
    config = config_lib.config_from_cli(a.config, overrides + ["--config.data.num_workers=0"])
    counts = shape_counts(config, a.batches)
    n = sum(counts.values())
    allowed = input_pipeline.batch_shapes(config) or "every pair"
    print(f"{len(counts)} batch shapes over {n} batches; allowed: {allowed}")
    print("| encoder width | decoder width | batches | share |")
    print("|---|---|---|---|")
    for (enc, dec), c in sorted(counts.items()):
        print(f"| {enc} | {dec} | {c} | {100 * c / n:.1f}% |")
    mean = sum((enc + dec) * c for (enc, dec), c in counts.items()) / n
    print(f"mean encoder + decoder text width: {mean:.2f} tokens")
    return 0


if __name__ == "__main__":
    sys.exit(main())
