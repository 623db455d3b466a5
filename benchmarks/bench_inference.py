"""Agent latency per turn and self-play throughput, on a checkpoint or on random weights.

  python -m benchmarks.bench_inference --checkpoint workdirs/tabletop_r0
  python -m benchmarks.bench_inference --config configs/tabletop_tiny.py --random_weights
  python -m benchmarks.bench_inference --config configs/sinvig_huge.py --random_weights      # on a GPU

Per-turn latency is `Agent.step` wall time (stop predictor + a question, or stop predictor + the
box), median and p90 over --turns turns after warm-up, at each --beams size; the dialogue context
cycles through 0..3 earlier turns (warm-up covers the same contexts, so no compile is timed). Self-play
throughput is games/s of `SelfPlayEngine` with the model Oracle stating the request, one game at a
time (batch 1) vs --batch games at once; by default the stop threshold is above 1 so every game plays
max_turns full turns (the worst case, and the same work at both batch sizes). Each timed self-play run
is preceded by an untimed play of the same games (greedy decoding is deterministic, so the timed run
meets only shapes compiled then: batch and encoder-text length buckets). Images are given as PIL images,
so preprocessing is included in self-play; latency reuses one prepared image, as the chat does. The
header gives the load average at the start: the CPU may be shared with other jobs.

Random weights rarely emit EOS, so every question and answer runs to max_question_len tokens: an
upper bound for a trained model. Without a tokenizer file (e.g. sinvig_huge with random weights) a
small synthetic SentencePiece tokenizer is trained on the prompt templates (--synthetic_tokenizer).
Extra `--config.a.b=value` arguments override the config (with --config). Prints a markdown table.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time

import jax
import numpy as np
from PIL import Image

from sinvig_jax import config_lib
from sinvig_jax.agent import Agent, prepare_image
from sinvig_jax.selfplay_engine import GameSpec, SelfPlayEngine
from sinvig_jax.tokenizer import Tokenizer

_WORDS = ("give me the red blue green yellow white black cup mug ball box bowl bottle plate book which one is it "
          "yes no left right top bottom near between second from please thanks big small that this on table do "
          "you mean a an of and i want pass hand over sorry don't understand what colour front behind").split()
REQUEST = "give me the cup please"
TURNS = [("do you mean the red one?", "no, the blue one"), ("the one on the left?", "yes"),
         ("is it the big one?", "the small one")]


def synthetic_tokenizer(out_dir: str, vocab_size: int = 1200) -> Tokenizer:
    rng = np.random.default_rng(0)
    sentences = [" ".join(rng.choice(_WORDS, rng.integers(2, 12))) for _ in range(3000)]
    return Tokenizer.train(sentences, os.path.join(out_dir, "synthetic.model"), vocab_size=vocab_size)


def random_image(rng: np.random.Generator, wh: tuple[int, int]) -> Image.Image:
    w, h = wh
    return Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8))


def percentile_ms(times: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(times) * 1e3, q))


def bench_latency(agent: Agent, image, turns: int) -> dict[str, dict[str, float]]:
    contexts = [TURNS[:k] for k in range(len(TURNS) + 1)]
    agent.max_turns = len(TURNS) + 1  # a question is always allowed in these contexts
    out = {}
    for kind, threshold in (("question", 1.01), ("box", 0.0)):
        agent.stop_threshold = threshold
        for ctx in contexts:  # warm-up: compiles every shape used below
            agent.step(image, REQUEST, ctx)
        times = []
        for i in range(turns):
            reply = agent.step(image, REQUEST, contexts[i % len(contexts)])
            assert reply.kind == kind, reply
            times.append(reply.latency_s)
        out[kind] = {"median_ms": percentile_ms(times, 50), "p90_ms": percentile_ms(times, 90)}
    return out


def make_games(n: int, wh: tuple[int, int], seed: int) -> list[GameSpec]:
    rng = np.random.default_rng(seed)
    w, h = wh
    games = []
    for i in range(n):
        x0, y0 = rng.uniform(0, 0.6 * w), rng.uniform(0, 0.6 * h)
        box = [x0, y0, x0 + rng.uniform(0.1, 0.4) * w, y0 + rng.uniform(0.1, 0.4) * h]
        games.append(GameSpec(image=random_image(rng, wh), target_box=box, image_id=f"bench-{seed}-{i}"))
    return games


def bench_selfplay(engine: SelfPlayEngine, batch: int, alone_games: int, wh) -> dict[str, float]:
    games = make_games(batch, wh, 1)
    engine.play(games)  # warm-up: compiles every shape the timed run uses
    t0 = time.perf_counter()
    results = engine.play(games)
    batched_s = time.perf_counter() - t0
    games = make_games(alone_games, wh, 3)
    for g in games:  # warm-up at batch 1
        engine.play([g])
    t0 = time.perf_counter()
    for g in games:
        engine.play([g])
    alone_s = time.perf_counter() - t0
    return {"batched_games_per_s": batch / batched_s, "alone_games_per_s": alone_games / alone_s,
            "mean_turns": float(np.mean([r.num_turns for r in results]))}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    argv, overrides = config_lib.split_config_args(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="workdir to load (Agent.load)")
    src.add_argument("--config", help="config file[:arg] (with --random_weights)")
    p.add_argument("--random_weights", action="store_true", help="initialise the --config model at random")
    p.add_argument("--tokenizer", default=None, help="tokenizer model (default: config.tokenizer.path)")
    p.add_argument("--synthetic_tokenizer", action="store_true", help="train a small tokenizer on the fly")
    p.add_argument("--beams", type=int, nargs="+", default=[1, 5])
    p.add_argument("--turns", type=int, default=30, help="timed turns per latency row")
    p.add_argument("--batch", type=int, default=64, help="games played at once in the batched run")
    p.add_argument("--alone_games", type=int, default=8, help="games played one at a time")
    p.add_argument("--max_turns", type=int, default=None, help="self-play turn cap (default config.decode)")
    p.add_argument("--stop_threshold", type=float, default=1.01, help="self-play stop threshold")
    p.add_argument("--image_wh", default="640,480", help="original image size W,H")
    p.add_argument("--max_batch", type=int, default=64, help="rows per model call (Agent chunk size)")
    p.add_argument("--skip_selfplay", action="store_true")
    a = p.parse_args(argv)
    wh = tuple(int(v) for v in a.image_wh.split(","))

    if a.checkpoint:
        base = Agent.load(a.checkpoint, tokenizer_path=a.tokenizer)
        config, variables, tok, source = base.config, base.variables, base.tokenizer, a.checkpoint
    else:
        if not a.random_weights:
            p.error("--config needs --random_weights (or pass --checkpoint)")
        config = config_lib.load_config(a.config, overrides)
        path = a.tokenizer or config.tokenizer.path
        if a.synthetic_tokenizer or not (path and os.path.isfile(path)):
            tok = synthetic_tokenizer(tempfile.mkdtemp(prefix="bench_tok_"))
            print(f"tokenizer: synthetic ({tok.vocab_size} ids; {path!r} not used)", file=sys.stderr)
        else:
            tok = Tokenizer.load(path)
        t0 = time.perf_counter()
        base = Agent.random(config, tok, seed=0)
        jax.block_until_ready(base.variables)
        print(f"random init {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        variables, source = base.variables, f"{a.config} (random weights)"
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(variables["params"]))
    dev = jax.devices()[0]
    header = (f"model {config.model.get('variant', '')} {n_params / 1e6:.1f}M params, {source}; "
              f"{dev.platform} {getattr(dev, 'device_kind', '')} x{jax.device_count()}, jax {jax.__version__}, "
              f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; image {wh[0]}x{wh[1]} -> "
              f"{config.model.image_size}px; max_question_len {base.max_text_len}; load average "
              f"{' '.join(f'{x:.1f}' for x in os.getloadavg())} (1/5/15 min) at start")
    print(header, file=sys.stderr)

    rows = []
    image = prepare_image(random_image(np.random.default_rng(0), wh))
    for beam in a.beams:
        agent = Agent(config, variables, tok, beam_size=beam)
        t0 = time.perf_counter()
        lat = bench_latency(agent, image, a.turns)
        print(f"beam {beam}: {time.perf_counter() - t0:.1f} s incl. compile", file=sys.stderr)
        for kind, label in (("question", "stop + question"), ("box", "stop + box")):
            rows.append(f"| latency per turn: {label} | beam {beam} | {lat[kind]['median_ms']:.1f} ms | "
                        f"{lat[kind]['p90_ms']:.1f} ms |")
    if not a.skip_selfplay:
        agent = Agent(config, variables, tok, beam_size=1, max_batch=a.max_batch)
        engine = SelfPlayEngine(agent, max_turns=a.max_turns, stop_threshold=a.stop_threshold)
        sp = bench_selfplay(engine, a.batch, a.alone_games, wh)
        rows.append(f"| self-play throughput, batch 1 ({a.alone_games} games, {sp['mean_turns']:.1f} turns/game) | "
                    f"beam 1 | {sp['alone_games_per_s']:.2f} games/s | {1e3 / sp['alone_games_per_s']:.0f} ms/game |")
        speedup = sp["batched_games_per_s"] / sp["alone_games_per_s"]
        rows.append(f"| self-play throughput, batch {a.batch} (model calls of <= {a.max_batch} rows) | beam 1 | "
                    f"{sp['batched_games_per_s']:.2f} games/s | {1e3 / sp['batched_games_per_s']:.0f} ms/game "
                    f"({speedup:.1f}x batch 1) |")

    print(f"\n{header}\n")
    print("| measurement | decoding | median (or rate) | p90 (or time per game) |")
    print("|---|---|---|---|")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
