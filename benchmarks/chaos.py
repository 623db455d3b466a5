"""Chaos run: random SIGKILLs of training, self-play and world generation, each resumed, compared with an
uninterrupted run; and the bad-input corpus of tests/test_reliability.py as a table.

  python -m benchmarks.chaos [--kills 3] [--what world,train,selfplay] [--seed 0] [--dir DIR]
  python -m benchmarks.chaos --corpus      # the bad-input corpus: input | entry point | exit | message

Each target runs once uninterrupted (the reference), then again in a fresh directory where it is killed
(SIGKILL, at a uniform random time within the reference's duration) `--kills` times, each kill followed by
the resuming command, and finally run to the end. Compared with the reference:
  world     every file of the world byte for byte (stats.json without its timings), after `--update` reruns;
  train     the loss of every step (each step logged once: no repeats after a resume), and the final
            checkpoint's parameters, bit for bit;
  selfplay  the merged selfplay_r1.arrayrecord byte for byte.
A mismatch is counted per compared item. Tiny shapes (WorldConfig.small, a 32-wide model, 12 steps), so a
2-core machine runs it in minutes; exit 1 on any mismatch or failed resume.
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import io
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

TINY_MODEL = {"d_model": 32, "num_heads": 2, "enc_layers": 1, "dec_layers": 1, "ffn_dim": 64, "resnet_width": 8,
              "resnet_stages": 2, "image_size": 16, "max_enc_text_len": 64, "max_dec_len": 24, "vocab_size": 1104,
              "dropout": 0.0, "drop_path": 0.0, "dtype": "float32"}


def env() -> dict:
    return dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")


def run(cmd: list[str], kill_after: float | None = None, log=None) -> tuple[int, float]:
    """Runs cmd (its output to `log`); with kill_after, SIGKILLs it after that many seconds if still running.
    (returncode, seconds); a killed run returns -9."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env(), stdout=log or subprocess.DEVNULL, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        proc.wait(timeout=kill_after)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # the run and any worker it started
        proc.wait()
    return proc.returncode, time.perf_counter() - t0


def chaos(name: str, fresh_cmd, resume_cmd, compare, ref_dir: str, dir_: str, kills: int, rng: random.Random,
          log) -> dict:
    """The reference run into ref_dir, then `kills` killed runs into dir_ each followed by a resume, then
    the comparison. fresh_cmd(d) / resume_cmd(d): the commands; compare(ref, d) -> (items, mismatches)."""
    rc, t_ref = run(fresh_cmd(ref_dir), log=log)
    assert rc == 0, f"{name}: the reference run failed (rc {rc}); see the log"
    killed = failed = attempts = 0
    cmd = fresh_cmd(dir_)
    while killed < kills and attempts < 4 * kills:
        attempts += 1
        rc, t = run(cmd, kill_after=rng.uniform(0.1, 0.9) * t_ref, log=log)
        if rc == -signal.SIGKILL:
            killed += 1
            cmd = resume_cmd(dir_)
        elif rc == 0:  # it ended before the kill: start again, so that each kill interrupts real work
            t_ref = min(t_ref, t)  # a warm compile cache makes later runs faster than the reference
            shutil.rmtree(dir_, ignore_errors=True)
            cmd = fresh_cmd(dir_)
        else:
            failed += 1
    rc, _ = run(cmd, log=log)
    failed += rc != 0
    items, mismatches = compare(ref_dir, dir_)
    return {"target": name, "kills": killed, "runs": attempts + 1, "resumes": killed, "failed_runs": failed,
            "compared": items, "mismatches": mismatches, "reference_s": round(t_ref, 1)}


# -- targets ------------------------------------------------------------------------------------------------


def world_cmds(base: list[str]):
    fresh = lambda d: [sys.executable, "-m", "data_pipelines.tabletop", "--out", d, *base]  # noqa: E731
    return fresh, lambda d: fresh(d) + ["--update"]


def compare_world(ref: str, got: str) -> tuple[int, int]:
    items = mismatches = 0
    for path in sorted(glob.glob(os.path.join(ref, "*"))):
        name = os.path.basename(path)
        other = os.path.join(got, name)
        items += 1
        if not os.path.exists(other):
            mismatches += 1
        elif name == "stats.json":
            strip = lambda s: {k: ({kk: {x: y for x, y in vv.items() if x != "seconds"} for kk, vv in v.items()}  # noqa: E731
                                   if k == "splits" else v) for k, v in s.items() if k != "seconds"}
            mismatches += strip(json.load(open(path))) != strip(json.load(open(other)))
        else:
            mismatches += open(path, "rb").read() != open(other, "rb").read()
    leftovers = [f for f in os.listdir(got) if ".tmp" in f]
    return items + 1, mismatches + bool(leftovers)


def train_cmds(world: str, steps: int, cache: str):
    overrides = [f"--config.model.{k}={v}" for k, v in TINY_MODEL.items()] + [
        f"--config.data.dir={world}", f"--config.tokenizer.path={world}/tokenizer.model",
        f"--config.train.total_steps={steps}", "--config.train.ckpt_every=3", "--config.train.log_every=1",
        "--config.train.keep_ckpts=2", f"--config.train.compile_cache={cache}"]
    cmd = lambda d: [sys.executable, "-m", "sinvig_jax.train", "--config", "configs/tabletop_tiny.py:smoke",  # noqa: E731
                     "--workdir", d, *overrides]
    return cmd, cmd


def compare_train(ref: str, got: str) -> tuple[int, int]:
    import jax
    import numpy as np

    from sinvig_jax import checkpoint as ckpt_lib
    from sinvig_jax.metric_writers import read_jsonl

    rows = lambda d: [(r["step"], r["loss"]) for r in read_jsonl(os.path.join(d, "metrics.jsonl")) if "loss" in r]  # noqa: E731
    a, b = rows(ref), rows(got)
    mismatches = int([s for s, _ in b] != [s for s, _ in a])  # each step once, in order
    mismatches += sum(x != y for x, y in zip(dict(a).values(), [dict(b).get(s) for s in dict(a)], strict=True))
    pa, pb = (ckpt_lib.load_for_inference(d)[1] for d in (ref, got))
    leaves = list(zip(jax.tree.leaves(pa), jax.tree.leaves(pb), strict=True))
    mismatches += sum(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in leaves)
    return 1 + len(a) + len(leaves), mismatches


def selfplay_cmds(checkpoint: str, pool: str):
    cmd = lambda d: [sys.executable, "-m", "sinvig_jax.selfplay", "--checkpoint", checkpoint, "--pool", pool,  # noqa: E731
                     "--out", d, "--chunk", "2", "--min_iou", "-1", "--no_progress"]
    return cmd, cmd


def compare_selfplay(ref: str, got: str) -> tuple[int, int]:
    a, b = (os.path.join(d, "selfplay_r1.arrayrecord") for d in (ref, got))
    leftovers = glob.glob(os.path.join(got, "**", "*.tmp-*"), recursive=True)
    return 2, int(not os.path.exists(b) or open(a, "rb").read() != open(b, "rb").read()) + bool(leftovers)


# -- the bad-input corpus -----------------------------------------------------------------------------------


def corpus_table(world: dict, checkpoint: str, root) -> list[tuple[str, str, int, str]]:
    """Runs tests/test_reliability.py's corpus in-process: (input, entry point, exit code, error line)."""
    import importlib
    import pathlib

    from tests.test_reliability import bad_inputs

    out = []
    for what, entry, argv, stdin, _ in bad_inputs(checkpoint, world, pathlib.Path(root)):
        err = io.StringIO()
        sys.stdin = io.TextIOWrapper(io.BytesIO(stdin), encoding="utf-8")
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                rc = importlib.import_module(f"sinvig_jax.{entry}").main(argv)
            except SystemExit as e:
                rc = e.code
        lines = [line for line in err.getvalue().splitlines() if line.startswith("error: ")]
        out.append((what, entry, rc, lines[0] if len(lines) == 1 and "Traceback" not in err.getvalue()
                    else f"NOT ONE LINE: {err.getvalue()[-300:]!r}"))
    sys.stdin = sys.__stdin__
    return out


def setup_world(dir_: str, log) -> str:
    """A small world with its tokenizer (the inputs of train and self-play)."""
    world = os.path.join(dir_, "world")
    if not os.path.exists(os.path.join(world, "tokenizer.model")):
        rc, _ = run([sys.executable, "-m", "data_pipelines.tabletop", "--out", world, "--small", "--no-progress"],
                    log=log)
        assert rc == 0, "world generation failed"
        from sinvig_jax.tokenizer import Tokenizer

        with open(os.path.join(world, "corpus.txt")) as f:
            Tokenizer.train(f.readlines(), os.path.join(world, "tokenizer.model"), vocab_size=1104)
    return world


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kills", type=int, default=3, help="SIGKILLs per target")
    p.add_argument("--what", default="world,train,selfplay")
    p.add_argument("--seed", type=int, default=0, help="the kill times")
    p.add_argument("--steps", type=int, default=12, help="train steps")
    p.add_argument("--dir", default=None, help="working directory (default: a fresh temporary one)")
    p.add_argument("--corpus", action="store_true", help="print the bad-input corpus's table instead")
    a = p.parse_args(argv)
    dir_ = a.dir or tempfile.mkdtemp(prefix="chaos-")
    os.makedirs(dir_, exist_ok=True)
    rng = random.Random(a.seed)
    with open(os.path.join(dir_, "runs.log"), "ab") as log:
        world = setup_world(dir_, log)
        train_fresh, train_resume = train_cmds(world, a.steps, os.path.join(dir_, "jax_cache"))
        ref_ckpt = os.path.join(dir_, "train_ref")
        if a.corpus:
            if not os.path.exists(os.path.join(ref_ckpt, "checkpoints")):
                assert run(train_fresh(ref_ckpt), log=log)[0] == 0, "the reference training run failed"
            shutil.rmtree(os.path.join(dir_, "corpus"), ignore_errors=True)
            rows = corpus_table({"dir": world, "tokenizer": os.path.join(world, "tokenizer.model")}, ref_ckpt,
                                os.path.join(dir_, "corpus"))
            print("| input | entry point | exit | message |\n|---|---|---|---|")
            for what, entry, rc, msg in rows:
                print(f"| {what} | {entry} | {rc} | `{msg.replace(dir_, '$DIR').replace('|', '/')}` |")
            return int(any(rc != 2 or msg.startswith("NOT") for _, _, rc, msg in rows))
        results = []
        for what in a.what.split(","):
            ref, got = os.path.join(dir_, f"{what}_ref"), os.path.join(dir_, f"{what}_chaos")
            for d in (got,) + (() if what == "train" else (ref,)):
                shutil.rmtree(d, ignore_errors=True)
            if what == "world":
                fresh, resume = world_cmds(["--small", "--no-progress", "--seed", "1"])
                results.append(chaos(what, fresh, resume, compare_world, ref, got, a.kills, rng, log))
            elif what == "train":
                shutil.rmtree(ref, ignore_errors=True)
                results.append(chaos(what, train_fresh, train_resume, compare_train, ref, got, a.kills, rng, log))
            elif what == "selfplay":
                if not os.path.exists(os.path.join(ref_ckpt, "checkpoints")):
                    assert run(train_fresh(ref_ckpt), log=log)[0] == 0, "the training run for self-play failed"
                fresh, resume = selfplay_cmds(ref_ckpt, os.path.join(world, "unlabeled.arrayrecord"))
                results.append(chaos(what, fresh, resume, compare_selfplay, ref, got, a.kills, rng, log))
            else:
                p.error(f"unknown target {what!r}")
            print(json.dumps(results[-1]), flush=True)
    print("| target | kills | resumes | failed runs | compared | mismatches | reference run (s) |\n"
          "|---|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r['target']} | {r['kills']} | {r['resumes']} | {r['failed_runs']} | {r['compared']} | "
              f"{r['mismatches']} | {r['reference_s']} |")
    return int(any(r["mismatches"] or r["failed_runs"] for r in results))


if __name__ == "__main__":
    raise SystemExit(main())
