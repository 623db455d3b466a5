"""`python -m sinvig_jax.serve`: load an agent, warm it up, serve the HTTP API with uvicorn.

    python -m sinvig_jax.serve --checkpoint workdirs/tabletop_r0 [--host 127.0.0.1 --port 8000]
    python -m sinvig_jax.serve --random_config configs/sinvig_huge.py --tokenizer data/tabletop/tokenizer.model

The server listens at once (/healthz answers); the model worker compiles the bucketed shapes first
(`--warmup all`, with JAX's persistent compilation cache, so a restart reads them) and /readyz says 200
when it is done. It binds loopback unless --host says otherwise; set an API key (--api_key or
SINVIG_API_KEY) before binding anything else.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import logging
import os
import socket
import sys
import threading
import time

from sinvig_jax import cli
from sinvig_jax.checkpoint import WEIGHTS

log = logging.getLogger("sinvig_jax.serve")

LOOPBACK = ("127.0.0.1", "localhost", "::1")


def build_parser() -> argparse.ArgumentParser:
    from sinvig_jax.serve.app import Limits

    p = argparse.ArgumentParser(prog="python -m sinvig_jax.serve", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="workdir (or checkpoints dir) to serve")
    src.add_argument("--random_config", help="serve random weights of this config (e.g. configs/sinvig_huge.py): "
                     "for sizing an accelerator, not for answers")
    p.add_argument("--tokenizer", default=None, help="tokenizer model (default: config.tokenizer.path)")
    p.add_argument("--which", default="latest", choices=["latest", "best"])
    p.add_argument("--weights", default="auto", choices=WEIGHTS)
    p.add_argument("--seed", type=int, default=0, help="--random_config's initialisation seed")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--max_batch", type=int, default=64, help="queries per batched call; 1 switches batching off")
    p.add_argument("--max_wait_ms", type=float, default=5.0, help="how long the worker gathers a batch")
    p.add_argument("--workers", type=int, default=2, help="model workers, each answering its own batch")
    p.add_argument("--worker_kind", default="auto", choices=["auto", "thread", "process"],
                   help="process: each worker a spawned process pinned to an equal share of the CPU cores, "
                   "loading the agent itself (on the 2-core CPU of BENCHMARKS.md, Service, it serves more "
                   "actions/s than threads, batching on or off); thread: threads sharing this process's "
                   "agent (an accelerator's); auto: process on the CPU backend")
    p.add_argument("--batch_timeout_s", type=float, default=300.0, help="a worker process that does not answer "
                   "a batch within this (compiles included, with --warmup none) is killed and started again")
    p.add_argument("--no_split", action="store_true", help="pad each role call to one batch bucket instead of "
                   "splitting it into the bucketed calls that the warm-up's timings make cheapest")
    p.add_argument("--max_queue", type=int, default=1024, help="queued queries beyond which requests get 503")
    p.add_argument("--batch_buckets", default=None, help="comma-separated batch sizes to pad to (default: powers "
                   "of two up to --max_batch); fewer buckets compile faster and pad more")
    p.add_argument("--text_buckets", default=None, help="comma-separated encoder-text lengths to pad to, ending at "
                   "the model's max_enc_text_len (default: agent.length_buckets)")
    p.add_argument("--warmup", default="all", choices=["all", "single", "none"],
                   help="compile every batch x text bucket at load (all), batch 1 only (single), or nothing")
    p.add_argument("--compile_cache", default=None, help="persistent compilation cache directory "
                   "(default: SINVIG_COMPILE_CACHE or ~/.cache/sinvig_jax/jax_compile)")
    p.add_argument("--beam_size", type=int, default=None)
    p.add_argument("--stop_threshold", type=float, default=None)
    p.add_argument("--max_turns", type=int, default=None, help="questions before the agent must answer")
    p.add_argument("--api_key", default=os.environ.get("SINVIG_API_KEY"),
                   help="require this key in the X-API-Key header of /v1/ routes (default: SINVIG_API_KEY)")
    for f in dataclasses.fields(Limits):
        p.add_argument(f"--{f.name}", type=type(f.default), default=f.default, help=f"limit (default {f.default})")
    p.add_argument("--access_log", action="store_true", help="log every request")
    p.add_argument("--log_level", default="info", choices=["debug", "info", "warning", "error"])
    cli.add_debug_flag(p)
    return p


def check_sources(a: argparse.Namespace) -> None:
    """UserError for a checkpoint or config that is not there (before anything slow starts)."""
    if a.checkpoint and not os.path.exists(a.checkpoint):
        raise cli.UserError(f"checkpoint {a.checkpoint!r} does not exist")
    if a.random_config and not os.path.isfile(a.random_config.split(":")[0]):
        raise cli.UserError(f"config {a.random_config!r} does not exist")
    if a.tokenizer and not os.path.isfile(a.tokenizer):
        raise cli.UserError(f"tokenizer {a.tokenizer!r} does not exist")


def load_agent(a: argparse.Namespace):
    """The Agent that `a` names (a checkpoint, or random weights of a config)."""
    from sinvig_jax.agent import Agent

    options = dict(beam_size=a.beam_size, stop_threshold=a.stop_threshold, max_turns=a.max_turns,
                   max_batch=max(1, a.max_batch))
    if a.batch_buckets:
        buckets = sorted({int(b) for b in a.batch_buckets.split(",") if b.strip()})
        if not buckets or buckets[0] < 1:
            raise cli.UserError(f"--batch_buckets {a.batch_buckets!r}: give positive batch sizes")
        options.update(batch_buckets=buckets, max_batch=buckets[-1])
    if a.text_buckets:
        options["enc_buckets"] = sorted({int(n) for n in a.text_buckets.split(",") if n.strip()})
    check_sources(a)
    if a.checkpoint:
        return Agent.load(a.checkpoint, tokenizer_path=a.tokenizer, which=a.which, weights=a.weights, **options)
    from sinvig_jax import config_lib
    from sinvig_jax import tokenizer as tk

    config = config_lib.load_config(a.random_config)
    path = a.tokenizer or config.get("tokenizer", {}).get("path", "")
    if not path or not os.path.isfile(path):
        raise cli.UserError(f"tokenizer {path!r} does not exist: pass --tokenizer")
    return Agent.random(config, tk.Tokenizer.load(path), seed=a.seed, **options)


class ServerThread:
    """A uvicorn server of `app` in a background thread (tests, the HRI app, notebooks).

    with ServerThread(app) as srv: requests to srv.url ... ; port 0 picks a free port."""

    def __init__(self, app, host: str = "127.0.0.1", port: int = 0, *, access_log: bool = False,
                 log_level: str = "warning"):
        import uvicorn

        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.socket = socket.socket(family, socket.SOCK_STREAM)
        self.socket.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.socket.bind((host, port))
        self.host, self.port = host, self.socket.getsockname()[1]
        config = uvicorn.Config(app, log_level=log_level, access_log=access_log, lifespan="on",
                                timeout_keep_alive=30, backlog=2048)
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.socket]}, daemon=True,
                                       name="sinvig-http")

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    def start(self, timeout: float = 30.0) -> ServerThread:
        self.thread.start()
        deadline = time.monotonic() + timeout
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"the HTTP server did not start on {self.url}")
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(10)
        self.socket.close()

    def __enter__(self) -> ServerThread:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _main(a: argparse.Namespace) -> int:
    import jax
    import uvicorn

    from sinvig_jax.agent import use_compile_cache
    from sinvig_jax.serve.app import Limits, create_app
    from sinvig_jax.serve.batcher import Batcher

    check_sources(a)
    if a.workers < 1:
        raise cli.UserError(f"--workers must be >= 1, got {a.workers}")
    if a.batch_timeout_s <= 0:
        raise cli.UserError(f"--batch_timeout_s must be > 0, got {a.batch_timeout_s}")
    logging.basicConfig(level=a.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if a.host not in LOOPBACK and not a.api_key:
        log.warning("binding %s without an API key: anyone who reaches this address can use the agent", a.host)
    limits = Limits(**{f.name: getattr(a, f.name) for f in dataclasses.fields(Limits)})
    if a.warmup != "none":
        log.info("compilation cache: %s", use_compile_cache(a.compile_cache))
    t0 = time.perf_counter()
    agent = load_agent(a)
    log.info("loaded %s in %.1f s (beam %d, stop threshold %g, at most %d questions)", agent.name,
             time.perf_counter() - t0, agent.beam_size, agent.stop_threshold, agent.max_turns)
    kind = a.worker_kind if a.worker_kind != "auto" else "process" if jax.default_backend() == "cpu" else "thread"
    processes = {"processes": a.workers, "agent_factory": functools.partial(load_agent, a),
                 "compile_cache": use_compile_cache(a.compile_cache),
                 "batch_timeout_s": a.batch_timeout_s} if kind == "process" else {}
    log.info("model workers: %d (%s)", a.workers, "processes pinned to cores" if processes else "threads")
    batcher = Batcher(agent, max_batch=max(1, a.max_batch) if not a.batch_buckets else agent.max_batch,
                      max_wait_ms=a.max_wait_ms, max_queue=a.max_queue, warmup=a.warmup, workers=a.workers,
                      split=not a.no_split, **processes).start()
    app = create_app(batcher, limits, api_key=a.api_key)

    def announce():
        batcher.ready.wait()
        log.info("ready: http://%s:%d (API docs at /docs), %.1f s after start", a.host, a.port,
                 time.perf_counter() - t0)

    threading.Thread(target=announce, daemon=True).start()
    try:
        uvicorn.run(app, host=a.host, port=a.port, log_level=a.log_level, access_log=a.access_log,
                    timeout_keep_alive=30, backlog=2048)
    finally:
        batcher.stop()
    return 0


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    from sinvig_jax.agent import AgentInputError

    return cli.run(lambda: _main(a), debug=a.debug, user_errors=(*cli.USER_ERRORS, AgentInputError, OSError))


if __name__ == "__main__":
    sys.exit(main())
