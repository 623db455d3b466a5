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

Each run also reports where the CPU time goes, in ms an action (Linux `/proc/self/task`): this
process's threads by role (`THREAD_ROLES`: the model workers, XLA's intra-op pool, XLA's other
native threads, the HTTP event loop, the request threads that decode images, the rest) and the
client threads' own (`time.thread_time`, summed over them), and the cores all of it kept busy. On a
CPU the ratio of two arms' CPU time an action bounds the ratio of their throughputs once the cores
are full.
Loopback only; bounded in actions and time. Prints a markdown table; --out writes JSON.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import functools
import json
import os
import platform
import sys
import threading
import time
from collections.abc import Sequence

import numpy as np

ARMS = ("on", "pad", "off")
# this process's threads by role, first match wins: (role, the Python thread name's or the OS thread
# name's prefix); Python threads are named by threading, XLA's by the OS ('tf_XLAEigen' is its
# intra-op pool, unnamed native threads keep the process's name)
THREAD_ROLES = (("model workers", "sinvig-model-worker"), ("dispatchers", "sinvig-model-dispatch"),
                ("XLA intra-op pool", "tf_XLAEigen"),
                ("HTTP event loop", "sinvig-http"), ("request threads", "AnyIO worker thread"),
                ("client threads", "client_"))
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
    p.add_argument("--workers", default="2", help="model workers per service: N threads, or pN worker processes "
                   "(`serve --worker_kind process`, each pinned to its cores); a list runs each arm at each")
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


def _stat(path: str) -> tuple[str, float] | None:
    """(name, CPU seconds) from a /proc stat file, None if it is gone (the thread or process ended)."""
    try:
        with open(path) as f:
            stat = f.read()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    return stat[stat.index("(") + 1:stat.rindex(")")], (int(fields[11]) + int(fields[12])) / tick


def thread_cpu(worker_pids: Sequence[int] = ()) -> dict[int, tuple[str, float]]:
    """{thread id: (role, CPU seconds so far)} of this process's threads, and of each worker process
    (all its threads, keyed -pid) in `worker_pids` (empty off Linux)."""
    python_names = {t.native_id: t.name for t in threading.enumerate()}
    out = {}
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return out
    for tid in tids:
        if (st := _stat(f"/proc/self/task/{tid}/stat")) is None:
            continue
        name = python_names.get(tid) or st[0]
        role = next((r for r, prefix in THREAD_ROLES if name.startswith(prefix)), None)
        if role is None:
            role = "other Python threads" if tid in python_names else "XLA's other native threads"
        out[tid] = (role, st[1])
    for pid in worker_pids:
        if (st := _stat(f"/proc/{pid}/stat")) is not None:
            out[-pid] = ("worker processes", st[1])
    return out


def cpu_split(before: dict, after: dict, actions: int, seconds: float, client_s: float) -> dict:
    """CPU ms an action by thread role between two `thread_cpu` snapshots; the clients' own CPU time
    (client_s) replaces their threads' share of this process (in process mode they have none here)."""
    roles: dict[str, float] = {}
    for tid, (role, s) in after.items():
        roles[role] = roles.get(role, 0.0) + s - before.get(tid, (role, 0.0))[1]
    roles.pop("client threads", None)
    server = sum(roles.values())
    per = {r: round(1000 * v / max(actions, 1), 3) for r, v in sorted(roles.items(), key=lambda x: -x[1])}
    return {"server_ms": round(1000 * server / max(actions, 1), 3), "server_ms_by_role": per,
            "client_ms": round(1000 * client_s / max(actions, 1), 3),
            "cores_busy": round((server + client_s) / seconds, 3) if seconds else 0.0}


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
    client_cpu: list[float] = []  # each client thread's CPU seconds
    server_ms: dict[str, list[float]] = {"total": [], "queue": [], "model": []}  # the replies' own latencies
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
            for k in server_ms:
                server_ms[k].append(float(reply.latency_ms.get(k, float("nan"))))

    def fail(e: Exception) -> None:
        with lock:
            state["errors"] += 1
            key = f"{getattr(e, 'status', '')} {getattr(e, 'code', type(e).__name__)}"
            state["error_kinds"][key] = state["error_kinds"].get(key, 0) + 1

    def worker(k: int) -> None:
        cpu0 = time.thread_time()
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
        with lock:
            client_cpu.append(time.thread_time() - cpu0)

    t0 = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(clients, thread_name_prefix="client") as pool:
        list(pool.map(worker, range(clients)))
    wall = time.perf_counter() - t0
    done = len(latencies)
    return {"clients": clients, "actions": done, "errors": state["errors"], "error_kinds": state["error_kinds"],
            "dialogues": state["dialogues"], "seconds": wall, "actions_per_s": done / wall if wall else 0.0,
            "p50_ms": percentile(latencies, 50) * 1000, "p99_ms": percentile(latencies, 99) * 1000,
            "mean_batch": float(np.mean(batch_sizes)) if batch_sizes else 0.0, "client_cpu_s": sum(client_cpu),
            "server_mean_ms": {k: float(np.nanmean(v)) if v else float("nan") for k, v in server_ms.items()},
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
    actions = sum(r["actions"] for r in runs)
    roles: dict[str, float] = {}  # each run's ms an action, weighted by its actions
    for r in runs:
        for k, v in r["cpu"]["server_ms_by_role"].items():
            roles[k] = roles.get(k, 0.0) + v * r["actions"] / max(actions, 1)
    cpu = {"server_ms": sum(roles.values()),
           "client_ms": sum(r["cpu"]["client_ms"] * r["actions"] for r in runs) / max(actions, 1),
           "server_ms_by_role": {k: round(v, 3) for k, v in sorted(roles.items(), key=lambda x: -x[1])}}
    return {"actions": actions, "actions_per_s": actions / seconds,
            "p50_ms": percentile(lat, 50), "p99_ms": percentile(lat, 99),
            "mean_batch": float(np.mean(sizes)) if sizes else 0.0, "cpu": cpu}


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
    workers = [w.strip() for w in a.workers.split(",")]
    bad = [w for w in workers if not (w.removeprefix("p").isdigit() and int(w.removeprefix("p")) >= 1)]
    if bad:
        sys.exit(f"error: --workers {bad}: give N (threads) or pN (processes), N >= 1")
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
        if w.startswith("p"):  # worker processes warm up on their own (from the compilation cache)
            kw.update(processes=int(w[1:]), agent_factory=functools.partial(load_agent, a), compile_cache=cache)
        else:
            kw.update(warmup="none", timings=timings, workers=int(w))
        t_ready = time.perf_counter()
        batcher = Batcher(agent, max_queue=4096, **kw).start()
        batcher.ready.wait()
        if batcher.error is not None:
            sys.exit(f"error: the model workers did not start: {batcher.error}")
        if batcher.processes:
            print(f"{w}: {batcher.processes} worker processes ready in {time.perf_counter() - t_ready:.1f} s",
                  flush=True)
        with ServerThread(create_app(batcher, Limits(request_timeout_s=300.0))) as srv:
            load_fn(srv.url, 2, 8, 60.0, seed=99)  # untimed: connections, threads, first batches
            for n in clients:
                pids = [p.process.pid for p in batcher._procs]
                before = thread_cpu(pids)
                r = load_fn(srv.url, n, a.actions, a.max_seconds)
                r.update(batching=arm, workers=w, clients_in=mode,
                         cpu=cpu_split(before, thread_cpu(pids), r["actions"], r["seconds"], r["client_cpu_s"]))
                result["runs"].append(r)
                print(f"workers {w} batching {arm:3s} clients {n:3d} ({mode}): {r['actions']} actions in "
                      f"{r['seconds']:.1f} s = {r['actions_per_s']:.1f}/s, p50 {r['p50_ms']:.0f} ms, p99 "
                      f"{r['p99_ms']:.0f} ms, mean batch {r['mean_batch']:.1f}, errors {r['errors']} "
                      f"{r['error_kinds'] or ''}", flush=True)
                c, m = r["cpu"], r["server_mean_ms"]
                print(f"  mean ms an action: at the client {np.mean(r['latencies_ms']):.1f}, in the server "
                      f"{m['total']:.1f} (queued {m['queue']:.1f}, its batch's model time {m['model']:.1f})",
                      flush=True)
                print(f"  CPU ms an action: server {c['server_ms']:.2f} ("
                      + ", ".join(f"{k} {v:.2f}" for k, v in c["server_ms_by_role"].items())
                      + f"), clients {c['client_ms']:.2f}; cores busy {c['cores_busy']:.2f}", flush=True)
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
    def worker_name(w: str) -> str:  # x2: two threads; p2: two processes
        return f" {w}" if w.startswith("p") else f" x{w}"

    name = {k: f"{k[0]}" + (worker_name(k[1]) if len(workers) > 1 else "") + (f" ({k[2]})" if len(modes) > 1 else "")
            for k in arms}
    ratios = [(k, ("off", k[1], k[2])) for k in arms if k[0] != "off" and ("off", k[1], k[2]) in arms]
    head = ["clients"] + [f"{name[k]}: actions/s | p50 / p99 ms | mean batch" for k in arms]
    head += [f"{name[k]} / {name[o]}" for k, o in ratios]
    print(f"\n{'workers ' + a.workers if len(workers) == 1 else 'xN: N worker threads, pN: N processes'}; clients in "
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
    print("\nCPU ms an action (this process's threads by role; the clients' own threads apart)\n")
    roles = sorted({k for r in rows.values() for k in r["cpu"]["server_ms_by_role"]},
                   key=lambda k: -max(r["cpu"]["server_ms_by_role"].get(k, 0.0) for r in rows.values()))
    print("| arm | clients | server | " + " | ".join(roles) + " | clients' threads |")
    print("|" + "---|" * (4 + len(roles)))
    for k in arms:
        for n in clients:
            r = rows.get((*k, n))
            if r:
                c = r["cpu"]
                print(f"| {name[k]} | {n} | {c['server_ms']:.2f} | "
                      + " | ".join(f"{c['server_ms_by_role'].get(x, 0.0):.2f}" for x in roles)
                      + f" | {c['client_ms']:.2f} |")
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
