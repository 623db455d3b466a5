"""Load test of the HTTP service on loopback: latency per action and throughput, batching on and off.

  python -m benchmarks.bench_serve --checkpoint workdirs/tabletop_r0 --data data/tabletop
  python -m benchmarks.bench_serve --random_config configs/tabletop_tiny.py --tokenizer data/tabletop/tokenizer.model

The service (`sinvig_jax.serve`: a Batcher and the FastAPI app under uvicorn) runs in this process on
127.0.0.1 at a free port; N client threads (`sinvig_jax.client.Client`, one keep-alive connection each)
play closed-loop dialogues over HTTP: start a session on a test-split image with its recorded request,
answer each question with the tabletop world's simulated user (rebuilt from the record, so answers are
truthful and dialogues as long as the model makes them), delete the session after the box. An action
is one reply of the agent (a session start or an answer); its latency is the client's wall time.
The client threads run in this process (--client_modes thread: they share the server's interpreter
lock) or in one spawned process beside it (process: as a robot's client would be); a list A/Bs them.

Per arm (batching on: --max_batch, --max_wait_ms, each role call split into the bucketed calls the
warm-up's timings make cheapest; pad: the same, each role call padded to one bucket; off: max_batch
1, no wait), --workers model threads and client count, the clients share --actions actions (bounded
by --max_seconds too): actions/s, latency p50 / p99 and the mean batch size the server saw (with
--repeats, each ratio pools the repeats and gives the range of the repeats' own ratios); errors
are counted, and any error fails the run (exit 1). Before that it measures the first action of a
service without warm-up (it compiles its shapes) against one after `Agent.warm_up` (JAX's persistent
compilation cache in --compile_cache makes a rerun's warm-up a read).
Loopback only; bounded in actions and time. Prints a markdown table; --out writes JSON.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import platform
import sys
import threading
import time

import numpy as np

ARMS = ("on", "pad", "off")
MODES = ("thread", "process")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint")
    src.add_argument("--random_config")
    p.add_argument("--tokenizer", default=None)
    p.add_argument("--data", default="data/tabletop", help="tabletop world dir (its --split records)")
    p.add_argument("--split", default="test")
    p.add_argument("--images", type=int, default=64, help="records to draw dialogues from")
    p.add_argument("--clients", default="1,8,32,64")
    p.add_argument("--arms", default="on,off", help="on: batching, each role call split by the warm-up's "
                   "timings; pad: batching, each role call padded to one bucket; off: one query at a time")
    p.add_argument("--actions", type=int, default=300, help="actions per (arm, clients) run")
    p.add_argument("--max_seconds", type=float, default=240.0, help="time bound per run")
    p.add_argument("--workers", default="2", help="model-worker threads per service, a list runs each arm at each")
    p.add_argument("--client_modes", default="thread", help="where the client threads run: thread (in the "
                   "server's process) or process (one spawned process); a list runs each arm in each")
    p.add_argument("--repeats", type=int, default=1, help="run the arms this many times, interleaved (A/B against "
                   "a machine whose pace drifts); the table pools the repeats")
    p.add_argument("--max_batch", type=int, default=64)
    p.add_argument("--max_wait_ms", type=float, default=5.0)
    p.add_argument("--batch_buckets", default=None, help="e.g. 1,4,16,64 (default: powers of two)")
    p.add_argument("--text_buckets", default=None, help="encoder-length buckets, ending at max_enc_text_len")
    p.add_argument("--compile_cache", default=None)
    p.add_argument("--skip_cold", action="store_true", help="skip the first-action measurement without warm-up")
    p.add_argument("--out", default=None)
    return p.parse_args(argv)


def load_agent(a):
    from sinvig_jax import config_lib
    from sinvig_jax import tokenizer as tk
    from sinvig_jax.agent import Agent

    opts = {"max_batch": a.max_batch}
    if a.batch_buckets:
        opts["batch_buckets"] = sorted(int(b) for b in a.batch_buckets.split(","))
        opts["max_batch"] = opts["batch_buckets"][-1]
    if a.text_buckets:
        opts["enc_buckets"] = sorted(int(b) for b in a.text_buckets.split(","))
    if a.checkpoint:
        return Agent.load(a.checkpoint, tokenizer_path=a.tokenizer, **opts)
    config = config_lib.load_config(a.random_config)
    return Agent.random(config, tk.Tokenizer.load(a.tokenizer or config.tokenizer.path), **opts)


def load_dialogues(a) -> list[tuple[bytes, str, object]]:
    """(image bytes, request, record) of --images records of the split."""
    from data_pipelines.records import read_records

    recs = []
    for r in read_records(os.path.join(a.data, f"{a.split}.arrayrecord")):
        if r.request and r.target >= 0:
            recs.append((r.image, r.request, r))
        if len(recs) >= a.images:
            break
    if not recs:
        sys.exit(f"error: no records with a request in {a.data}/{a.split}.arrayrecord")
    return recs


def percentile(xs, q):
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


def run_load(url: str, dialogues, clients: int, actions: int, max_seconds: float, seed: int = 0) -> dict:
    """`clients` threads play dialogues until `actions` actions (or max_seconds) in all."""
    from data_pipelines.tabletop.user import SimulatedUser
    from sinvig_jax.client import Client, ServiceError

    lock = threading.Lock()
    state = {"actions": 0, "errors": 0, "error_kinds": {}, "dialogues": 0}
    latencies: list[float] = []
    batch_sizes: list[int] = []
    deadline = time.perf_counter() + max_seconds

    def take() -> bool:
        with lock:
            if state["actions"] >= actions or time.perf_counter() > deadline:
                return False
            state["actions"] += 1
            return True

    def record(t0: float, reply) -> None:
        with lock:
            latencies.append(time.perf_counter() - t0)
            batch_sizes.append(reply.batch_size)

    def fail(e: Exception) -> None:
        with lock:
            state["errors"] += 1
            key = f"{getattr(e, 'status', '')} {getattr(e, 'code', type(e).__name__)}"
            state["error_kinds"][key] = state["error_kinds"].get(key, 0) + 1

    def worker(k: int) -> None:
        client = Client(url, timeout=120)
        rng = np.random.default_rng(seed * 1000 + k)
        n = 0
        while take():
            image, request, rec = dialogues[(k * 7919 + n) % len(dialogues)]
            n += 1
            user = SimulatedUser.from_record(rec, rng=rng)
            try:
                t0 = time.perf_counter()
                s = client.start(image, request)
                record(t0, s.reply)
                while s.action.kind == "question" and take():
                    answer = user.answer(s.action.question)
                    t0 = time.perf_counter()
                    s.answer(answer)
                    record(t0, s.reply)
                s.close()
                with lock:
                    state["dialogues"] += 1
            except (ServiceError, OSError) as e:
                fail(e)
        client.close()

    t0 = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(clients) as pool:
        list(pool.map(worker, range(clients)))
    wall = time.perf_counter() - t0
    done = len(latencies)
    return {"clients": clients, "actions": done, "errors": state["errors"], "error_kinds": state["error_kinds"],
            "dialogues": state["dialogues"], "seconds": wall, "actions_per_s": done / wall if wall else 0.0,
            "p50_ms": percentile(latencies, 50) * 1000, "p99_ms": percentile(latencies, 99) * 1000,
            "mean_batch": float(np.mean(batch_sizes)) if batch_sizes else 0.0,
            "latencies_ms": [round(x * 1000, 3) for x in latencies], "batch_sizes": batch_sizes}


_CHILD_DIALOGUES: list = []


def _child_init(data: str, split: str, images: int) -> None:
    """Initializer of the client process: its own copy of the dialogues."""
    _CHILD_DIALOGUES[:] = load_dialogues(argparse.Namespace(data=data, split=split, images=images))


def _child_run(url: str, clients: int, actions: int, max_seconds: float, seed: int = 0) -> dict:
    return run_load(url, _CHILD_DIALOGUES, clients, actions, max_seconds, seed=seed)


class ClientProcess:
    """The load generator in one spawned process (started once, reused by every run)."""

    def __init__(self, a):
        import multiprocessing

        self.pool = concurrent.futures.ProcessPoolExecutor(
            1, mp_context=multiprocessing.get_context("spawn"), initializer=_child_init,
            initargs=(a.data, a.split, a.images))

    def run(self, url: str, clients: int, actions: int, max_seconds: float, seed: int = 0) -> dict:
        return self.pool.submit(_child_run, url, clients, actions, max_seconds, seed).result()

    def close(self) -> None:
        self.pool.shutdown()


def pooled(runs: list[dict]) -> dict:
    """One (arm, workers, clients) cell over its repeated runs: actions over seconds, pooled latencies."""
    lat = [x for r in runs for x in r["latencies_ms"]]
    sizes = [x for r in runs for x in r["batch_sizes"]]
    seconds = sum(r["seconds"] for r in runs)
    return {"actions": sum(r["actions"] for r in runs), "actions_per_s": sum(r["actions"] for r in runs) / seconds,
            "p50_ms": percentile(lat, 50), "p99_ms": percentile(lat, 99),
            "mean_batch": float(np.mean(sizes)) if sizes else 0.0}


def first_actions(batcher_kw, agent, dialogues, n: int = 3) -> list[float]:
    """Latencies (s) of the first n actions of a fresh service (one client, one dialogue each start)."""
    from sinvig_jax.client import Client
    from sinvig_jax.serve.app import create_app
    from sinvig_jax.serve.batcher import Batcher
    from sinvig_jax.serve.server import ServerThread

    batcher = Batcher(agent, **batcher_kw).start()
    batcher.ready.wait()
    out = []
    with ServerThread(create_app(batcher)) as srv:
        c = Client(srv.url, timeout=600)
        for k in range(n):
            image, request, _ = dialogues[k]
            t0 = time.perf_counter()
            c.start(image, request).close()
            out.append(time.perf_counter() - t0)
        c.close()
    batcher.stop()
    return out


def main(argv=None) -> int:
    a = parse_args(argv)
    import jax

    from sinvig_jax.agent import use_compile_cache
    from sinvig_jax.serve.app import Limits, create_app
    from sinvig_jax.serve.batcher import Batcher
    from sinvig_jax.serve.server import ServerThread

    cache = use_compile_cache(a.compile_cache)
    cache_entries = len(os.listdir(cache)) if os.path.isdir(cache) else 0
    load = os.getloadavg()
    print(f"# bench_serve on {platform.node()} ({os.cpu_count()} CPUs, load {load[0]:.2f} {load[1]:.2f} "
          f"{load[2]:.2f}), jax {jax.__version__} {jax.default_backend()}, {time.strftime('%F', time.gmtime())}")
    t0 = time.perf_counter()
    agent = load_agent(a)
    dialogues = load_dialogues(a)
    print(f"agent {agent.name}: loaded in {time.perf_counter() - t0:.1f} s; batch buckets {agent.batch_buckets}, "
          f"text buckets {agent.enc_buckets}; {len(dialogues)} dialogues from {a.data}/{a.split}", flush=True)
    result: dict = {"agent": agent.name, "load": load, "date": time.strftime("%F", time.gmtime()), "runs": []}

    if not a.skip_cold:  # first actions without warm-up: each new shape compiles in the request
        cold = first_actions({"max_batch": 1, "warmup": "none"}, agent, dialogues)
        result["first_actions_cold_s"] = cold
        print(f"no warm-up: first actions {', '.join(f'{x:.2f}' for x in cold)} s", flush=True)
    t0 = time.perf_counter()
    timings: dict = {}  # each warm program's seconds: the batcher's cost table for splitting a batch
    warm = agent.warm_up(batch_sizes=[b for b in agent.batch_buckets if b <= a.max_batch], timings=timings)
    result["warmup"] = dict(warm, cache_entries_before=cache_entries)
    print(f"warm-up: {warm['programs']} programs in {warm['seconds']:.1f} s (compilation cache {cache_entries} "
          "entries before)", flush=True)
    after = first_actions({"max_batch": 1, "warmup": "none"}, agent, dialogues[3:])
    result["first_actions_warm_s"] = after
    print(f"after warm-up: first actions {', '.join(f'{x * 1000:.0f}' for x in after)} ms", flush=True)

    clients = [int(c) for c in a.clients.split(",")]
    workers = [int(w) for w in a.workers.split(",")]
    modes = a.client_modes.split(",")
    unknown = [arm for arm in a.arms.split(",") if arm not in ARMS] + [m for m in modes if m not in MODES]
    if unknown:
        sys.exit(f"error: unknown arms or client modes {unknown}: use {', '.join(ARMS)}; {', '.join(MODES)}")
    child = ClientProcess(a) if "process" in modes else None
    cells = [(w, arm, m) for _ in range(a.repeats) for m in modes for w in workers for arm in a.arms.split(",")]
    for w, arm, mode in cells:
        kw = ({"max_batch": a.max_batch, "max_wait_ms": a.max_wait_ms, "split": arm == "on"} if arm != "off"
              else {"max_batch": 1, "max_wait_ms": 0.0})
        load_fn = child.run if mode == "process" else (lambda url, *args, **kw: run_load(url, dialogues, *args, **kw))
        batcher = Batcher(agent, warmup="none", max_queue=4096, timings=timings, workers=w, **kw).start()
        batcher.ready.wait()
        with ServerThread(create_app(batcher, Limits(request_timeout_s=300.0))) as srv:
            load_fn(srv.url, 2, 8, 60.0, seed=99)  # untimed: connections, threads, first batches
            for n in clients:
                r = load_fn(srv.url, n, a.actions, a.max_seconds)
                r.update(batching=arm, workers=w, clients_in=mode)
                result["runs"].append(r)
                print(f"workers {w} batching {arm:3s} clients {n:3d} ({mode}): {r['actions']} actions in "
                      f"{r['seconds']:.1f} s = {r['actions_per_s']:.1f}/s, p50 {r['p50_ms']:.0f} ms, p99 "
                      f"{r['p99_ms']:.0f} ms, mean batch {r['mean_batch']:.1f}, errors {r['errors']} "
                      f"{r['error_kinds'] or ''}", flush=True)
        batcher.stop()
    if child:
        child.close()

    repeats: dict[tuple, list[dict]] = {}  # (arm, workers, client mode, clients) -> its runs
    for r in result["runs"]:
        repeats.setdefault((r["batching"], r["workers"], r["clients_in"], r["clients"]), []).append(r)
    rows = {k: pooled(v) for k, v in repeats.items()}
    result["table"] = [dict(zip(("batching", "workers", "clients_in", "clients"), k, strict=True), **v)
                       for k, v in rows.items()]
    arms = [(arm, w, m) for m in modes for w in workers for arm in ARMS if (arm, w, m, clients[0]) in rows]
    name = {k: f"{k[0]}" + (f" x{k[1]}" if len(workers) > 1 else "") + (f" ({k[2]})" if len(modes) > 1 else "")
            for k in arms}
    ratios = [(k, ("off", k[1], k[2])) for k in arms if k[0] != "off" and ("off", k[1], k[2]) in arms]
    head = ["clients"] + [f"{name[k]}: actions/s | p50 / p99 ms | mean batch" for k in arms]
    head += [f"{name[k]} / {name[o]}" for k, o in ratios]
    print(f"\n{'workers ' + a.workers if len(workers) == 1 else 'arm xN: N model workers'}; clients in "
          f"{a.client_modes}\n")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * (1 + 3 * len(arms) + len(ratios)))
    for n in clients:
        cells = [str(n)]
        for k in arms:
            r = rows.get((*k, n))
            cells += ([f"{r['actions_per_s']:.1f}", f"{r['p50_ms']:.0f} / {r['p99_ms']:.0f}", f"{r['mean_batch']:.1f}"]
                      if r else ["-"] * 3)
        for k, o in ratios:
            r, off = rows.get((*k, n)), rows.get((*o, n))
            cell = f"{r['actions_per_s'] / off['actions_per_s']:.2f}x" if r and off else "-"
            each = [x["actions_per_s"] / y["actions_per_s"] for x, y in zip(repeats.get((*k, n), []),
                                                                             repeats.get((*o, n), []), strict=False)]
            if r and off and len(each) > 1:  # the repeats ran interleaved: each one's ratio shows the drift
                cell += f" ({min(each):.2f}-{max(each):.2f})"
                result.setdefault("repeat_ratios", {})[f"{name[k]} / {name[o]} @ {n}"] = [round(x, 3) for x in each]
            cells.append(cell)
        print("| " + " | ".join(cells) + " |")
    total = sum(r["actions"] for r in result["runs"])
    errors = sum(r["errors"] for r in result["runs"])
    result.update(total_actions=total, total_errors=errors)
    print(f"\n{total} actions, {errors} errors; load at the end {os.getloadavg()[0]:.2f}")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(result, f, indent=1)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
