"""Dynamic batching: model workers (threads, or processes pinned to cores) own the agent; requests enqueue.

    batcher = Batcher(agent, max_batch=64, max_wait_ms=5)
    batcher.start()                                   # warms the agent up in the worker, then serves
    action = await batcher.submit(Query("step", image, request, turns))

The worker takes the first query that arrives, gathers whatever else arrives within `max_wait_ms`
(at most `max_batch` queries, from every HTTP session and one-shot call alike; it waits only while a
request is being read that will bring one, `arriving()`, so a lone client pays no wait) and answers them all
with one batched call per role, as the self-play engine does for its games:
  1. image features of the queries that have none yet (one ResNet call; a session keeps its row),
  2. the stop predictor over every query (one call),
  3. the Questioner over the 'step' queries that are not clear and under the question cap, and the
     Guesser over the rest (one call each).
So a batch costs at most four role calls whatever its size, and throughput grows with load instead
of queueing one query behind another. `max_batch=1` switches batching off (the A/B baseline).

Each call pads its rows to a batch bucket (repeating the first row) so jit only ever sees the
bucketed shapes that `Agent.warm_up` compiles. With the warm programs' timings (measured by the
warm-up, or passed in as `timings`), a role call runs as the cheapest set of bucketed calls that
covers its rows (`agent.cheapest_cover`): 18 rows as 16 + 2 rather than one call padded to 32, which
costs about twice as much on a CPU. `split=False` pads every role call to one bucket. Image features
are kept on the host (numpy, one row per image) and stacked per call: one host-to-device copy per
call, and no device-side gathers, whose shapes would depend on the batch's make-up and compile anew.

`workers` threads each take a batch and answer it, so batches overlap: on a CPU most of a small
batch's ops run on the thread that calls them, and one worker leaves the other core idle.

`processes=N` (with `agent_factory`, a picklable function that builds the same agent) runs the model in
N spawned worker processes instead, each pinned to one CPU core (round robin) and fed by a dispatcher
thread here that gathers its batches as above and sends them over a pipe (the queries' text, image
sizes, the pixels of images without a feature row yet, feature rows). On a CPU this serves more in
both arms: two worker threads share XLA's intra-op pool, whose threads spin between a call's many
small ops on the core the other worker needs, and the interpreter lock with the HTTP loop; pinned
processes leave each call its core and keep both cores busy (BENCHMARKS.md, Service: +2-23% actions/s
with batching, +35-55% without, at 32 clients, in two runs). A worker process that dies is started again (its warm-up
read from the compilation cache, given `compile_cache`); the batch it died with fails and its queries
are retried one by one on the new one. Each must load the agent the service announces (its name, with
the checkpoint's step): serve a workdir that training no longer writes to. One that does not answer a
batch within `batch_timeout_s` is killed, and the same follows.

A failing batch is retried query by query, so one bad query fails alone and the worker goes on.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import dataclasses
import logging
import multiprocessing
import os
import queue
import sys
import threading
import time
from collections.abc import Callable, Sequence

import jax
import numpy as np
from PIL import Image

from sinvig_jax.agent import Agent, PreparedImage, bucket, cheapest_cover
from sinvig_jax.inference import ImageFeatures

log = logging.getLogger(__name__)

KINDS = ("step", "ground")


def _gray(size: int) -> PreparedImage:
    return PreparedImage(Image.new("RGB", (size, size), (128, 128, 128)))


class _WorkerImage(PreparedImage):
    """An image as a worker process sees it: its size, and its model pixels where the image has no
    feature row yet (the original image stays in the HTTP process)."""

    def __init__(self, size: tuple[int, int], pixels: dict[int, np.ndarray]):
        self._size, self._pixels, self.image = (int(size[0]), int(size[1])), pixels, None

    @property
    def width(self) -> int:
        return self._size[0]

    @property
    def height(self) -> int:
        return self._size[1]

    def pixels(self, size: int) -> np.ndarray:
        if size not in self._pixels:
            raise RuntimeError("the worker process got a query without its image's pixels or features")
        return self._pixels[size]


def _process_main(conn, agent_factory: Callable[[], Agent], cpus: set[int] | None, options: dict,
                  compile_cache: str | None) -> None:
    """A worker process: pin to `cpus` (before JAX starts, so XLA sizes its pool to them), build the
    agent, warm up, then answer each batch that comes down `conn` until None or EOF. On Linux it is
    killed when the thread that started it ends (prctl PR_SET_PDEATHSIG): a server that dies, or is
    stopped by a signal that skips its clean-up (uvicorn re-raises SIGTERM after its shutdown), leaves
    no worker behind."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # 1 = PR_SET_PDEATHSIG
    if cpus and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, cpus)
    try:
        if compile_cache is not None:
            from sinvig_jax.agent import use_compile_cache

            use_compile_cache(compile_cache)
        worker = Batcher(agent_factory(), **options)
        worker._warm_up()
    except BaseException as e:  # noqa: BLE001 - reported to the parent, which reports readiness
        log.exception("worker process failed to start")  # the traceback, on this process's stderr
        with contextlib.suppress(OSError):  # the parent may be gone
            conn.send(("error", RuntimeError(f"worker process failed to start: {type(e).__name__}: {e}")))
        return
    try:
        conn.send(("ready", (worker.agent.name, worker.warmup_result, worker.costs)))
    except OSError:  # the parent stopped (or died) during the warm-up
        return
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        queries = [Query(kind, _WorkerImage(size, pixels), request, turns, feats)
                   for kind, size, pixels, request, turns, feats in msg]
        try:
            reply = ("ok", worker._actions(queries))
        except Exception as e:  # noqa: BLE001 - sent back: the parent retries query by query
            reply = ("error", e)
        try:
            conn.send(reply)
        except Exception as e:  # noqa: BLE001 - an exception that does not pickle
            conn.send(("error", RuntimeError(f"{type(reply[1]).__name__}: {reply[1]}; ({e})")))


class _WorkerProcess:
    """One worker process and its pipe, seen from the dispatcher thread that feeds it."""

    def __init__(self, index: int, agent_factory, cpus, options: dict, compile_cache: str | None):
        ctx = multiprocessing.get_context("spawn")  # a fresh interpreter: no forked JAX state
        self.index = index
        self.ready = False
        self._lock = threading.Lock()  # one exchange on the pipe at a time (a dispatcher's, or close's)
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_process_main, args=(child, agent_factory, cpus, options, compile_cache),
                                   name=f"sinvig-model-process-{index}", daemon=True)
        self.process.start()
        child.close()

    def wait_ready(self, name: str):
        """Waits for the warm-up; (warm-up result, costs). The process must have loaded the agent named
        `name` (a workdir whose latest step moved on since the service loaded it would not be)."""
        status, payload = self._recv()
        if status != "ready":
            raise payload
        loaded, warmup, costs = payload
        if loaded != name:
            raise RuntimeError(f"model worker process {self.index} loaded {loaded!r}, the service serves {name!r} "
                               "(the checkpoint changed under the service?)")
        self.ready = True
        return warmup, costs

    def _recv(self):
        try:
            return self.conn.recv()
        except (EOFError, OSError) as e:
            self.process.join(1.0)
            raise RuntimeError(f"model worker process {self.index} exited (code {self.process.exitcode})") from e

    def actions(self, batch: list[Query], image_size: int, timeout: float | None = None) -> list[tuple]:
        """The batch's actions; a process that does not answer within `timeout` s is killed (RuntimeError)."""
        msg = [(q.kind, (q.image.width, q.image.height),
                {image_size: q.image.pixels(image_size)} if q.features is None else {},
                q.request, q.turns, q.features) for q in batch]
        with self._lock:
            try:
                self.conn.send(msg)
            except (BrokenPipeError, OSError) as e:
                raise RuntimeError(f"model worker process {self.index} is gone (code {self.process.exitcode})") from e
            if timeout is not None and not self.conn.poll(timeout):
                self.process.kill()  # hung: the next batch starts a new one
                self.process.join(5.0)
                raise RuntimeError(f"model worker process {self.index} did not answer a batch of {len(batch)} within "
                                   f"{timeout:g} s; it was killed")
            status, payload = self._recv()
        if status != "ok":
            raise payload
        return payload

    def alive(self) -> bool:
        return self.process.is_alive()

    def close(self, timeout: float = 5.0) -> None:
        """Ends the process: None down the pipe (it finishes its batch and exits), else a kill. A
        process still warming up is killed at once: it holds nothing to finish, and SIGTERM may be
        caught by a library's handler while it compiles."""
        if not self.ready:
            self.process.kill()
        elif self._lock.acquire(timeout=timeout):  # else a dispatcher is stuck in an exchange
            try:
                with contextlib.suppress(OSError):
                    self.conn.send(None)
            finally:
                self._lock.release()
        self.process.join(timeout)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(timeout)
        self.conn.close()


class _Arrival:
    def __init__(self, batcher: Batcher):
        self.batcher, self.open = batcher, True

    def done(self) -> None:
        if self.open:
            self.open = False
            with self.batcher._arriving_lock:
                self.batcher._arriving -= 1


class Overloaded(RuntimeError):
    """The queue holds `max_queue` queries already: the caller should retry later (HTTP 503)."""


@dataclasses.dataclass
class Query:
    """One role call to answer. kind 'step': stop predictor, then a question or the final box (as
    `Agent.step`); kind 'ground': the box now (one-shot grounding, online correction). `features`: the
    image's feature row from an earlier Action of the same image (else computed)."""

    kind: str
    image: PreparedImage
    request: str
    turns: tuple[tuple[str, str], ...] = ()
    features: np.ndarray | None = None
    future: concurrent.futures.Future = dataclasses.field(default_factory=concurrent.futures.Future, repr=False)
    enqueued: float = 0.0

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"query kind must be one of {KINDS}, got {self.kind!r}")


@dataclasses.dataclass(frozen=True)
class Action:
    """The agent's reply to one Query: a question, or a box (pixel xyxy of the original image)."""

    kind: str  # 'question' | 'box'
    question: str | None
    box: np.ndarray | None
    p_yes: float  # the stop predictor's p("yes, it is clear") for the query's dialogue
    stopped_by: str | None  # box only: 'predictor' | 'cap' (question cap) | 'request' (a 'ground' query)
    features: np.ndarray  # the image's feature row, for the next query on the same image
    queue_s: float  # enqueued -> its batch started
    model_s: float  # its batch's model time
    batch_size: int  # queries in its batch


class Batcher:
    """The model worker (see the module docstring). Thread-safe `submit_future`; `submit` for asyncio."""

    def __init__(self, agent: Agent, *, max_batch: int = 64, max_wait_ms: float = 5.0, max_queue: int = 1024,
                 warmup: str = "all", warmup_fn: Callable[[Agent], object] | None = None, split: bool = True,
                 timings: dict[tuple[str, int, int], float] | None = None, workers: int = 1,
                 processes: int = 0, agent_factory: Callable[[], Agent] | None = None, pin: bool = True,
                 compile_cache: str | None = None, batch_timeout_s: float = 300.0):
        if max_batch < 1 or max_batch > agent.max_batch:
            raise ValueError(f"max_batch must be in [1, {agent.max_batch}] (the agent's max_batch), got {max_batch}")
        if warmup not in ("all", "single", "none"):
            raise ValueError(f"warmup must be all, single or none, got {warmup!r}")
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        if processes < 0 or (processes and agent_factory is None):
            raise ValueError(f"processes must be >= 0 and, when > 0, come with an agent_factory (got {processes})")
        if processes and warmup_fn is not None:
            raise ValueError("warmup_fn runs in this process: it cannot warm up worker processes")
        self.agent = agent
        self.processes = int(processes)
        self.workers = self.processes or int(workers)
        self._factory, self._pin, self._compile_cache = agent_factory, bool(pin), compile_cache
        self.batch_timeout_s = float(batch_timeout_s)  # a worker process's bound on one batch (compiles included)
        self._procs: list[_WorkerProcess] = []
        self._timings = timings
        self._threads: list[threading.Thread] = []
        self._stats_lock = threading.Lock()
        self.max_batch = int(max_batch)
        self.max_wait_s = max(0.0, float(max_wait_ms)) / 1000.0
        self.max_queue = int(max_queue)
        self.warmup = warmup
        self._warmup_fn = warmup_fn
        self.split = bool(split)
        self.costs: dict[str, dict[int, float]] = {}  # role -> {batch bucket: seconds}, from the timings
        if timings:
            self._set_costs(timings)
        self._placement = None
        self._arriving = 0  # requests being read whose query is not queued yet (see arriving())
        self._arriving_lock = threading.Lock()
        self._queue: queue.Queue[Query] = queue.Queue()
        self._stopping = threading.Event()
        self.ready = threading.Event()
        self.warmup_result: dict | None = None
        self.error: BaseException | None = None  # a warm-up failure (the service is then never ready)
        # metrics, read by the app (ints and a histogram; written by the worker only)
        self.batches = 0
        self.queries = 0
        self.failed = 0
        self.batch_sizes: collections.Counter[int] = collections.Counter()
        self.model_seconds = 0.0

    # -- life cycle ------------------------------------------------------------------------------------
    def start(self) -> Batcher:
        if not self._threads:
            self._threads.append(threading.Thread(target=self._run, name="sinvig-model-worker", daemon=True))
            self._threads[0].start()
        return self

    def stop(self, timeout: float = 10.0) -> None:
        self._stopping.set()
        for p in list(self._procs):
            if not p.ready:  # warming up: no batch to finish
                p.close(1.0)
        for t in self._threads:
            t.join(timeout)
        for p in list(self._procs):
            p.close()
        while True:  # whatever is still queued is cancelled, not left hanging
            try:
                self._queue.get_nowait().future.cancel()
            except queue.Empty:
                break

    @property
    def pending(self) -> int:
        return self._queue.qsize()

    def warmup_batches(self) -> tuple[int, ...]:
        """The batch buckets this batcher's calls can use."""
        return tuple(b for b in self.agent.batch_buckets if b <= bucket(self.max_batch, self.agent.batch_buckets))

    # -- submitting ------------------------------------------------------------------------------------
    @contextlib.contextmanager
    def arriving(self):
        """Marks a request that is being read and will submit a query: while any is, the worker waits
        (at most max_wait_ms) for its query to join the batch; with none it starts at once. The mark
        ends when the query is queued (`submit(..., arrival=)`) or the block exits."""
        arrival = _Arrival(self)
        with self._arriving_lock:
            self._arriving += 1
        try:
            yield arrival
        finally:
            arrival.done()

    def submit_future(self, q: Query, arrival: _Arrival | None = None) -> concurrent.futures.Future:
        try:
            if self._stopping.is_set():
                raise RuntimeError("the model worker is stopped")
            if self._queue.qsize() >= self.max_queue:
                raise Overloaded(f"{self._queue.qsize()} queries are waiting (max_queue {self.max_queue}); "
                                 "retry later")
            q.enqueued = time.perf_counter()
            self._queue.put(q)
        finally:
            if arrival is not None:
                arrival.done()
        return q.future

    async def submit(self, q: Query, timeout: float | None = None, arrival: _Arrival | None = None) -> Action:
        """The Action for `q`; TimeoutError after `timeout` s (the query is then cancelled)."""
        fut = asyncio.wrap_future(self.submit_future(q, arrival))
        return await asyncio.wait_for(fut, timeout)

    # -- the worker ------------------------------------------------------------------------------------
    def _process_options(self) -> dict:
        """The worker processes' own Batcher: it plans and answers each batch, never gathers one."""
        return {"max_batch": self.max_batch, "max_wait_ms": 0.0, "warmup": self.warmup, "split": self.split,
                "timings": self._timings}

    def _cpus(self, index: int) -> set[int] | None:
        """Worker process `index`'s cores: an equal slice of this process's (one core each on 2 cores with
        2 workers), or one core, round robin, when there are more workers than cores."""
        if not self._pin or not hasattr(os, "sched_getaffinity"):
            return None
        cpus = sorted(os.sched_getaffinity(0))
        if self.processes > len(cpus):
            return {cpus[index % len(cpus)]}
        per = len(cpus) // self.processes
        return set(cpus[index * per:(index + 1) * per])

    def _spawn(self, index: int) -> _WorkerProcess:
        return _WorkerProcess(index, self._factory, self._cpus(index), self._process_options(), self._compile_cache)

    def _run_processes(self) -> None:
        threading.current_thread().name = "sinvig-model-dispatch-0"
        try:  # side by side, each on its own cores: a read of the compilation cache, or a compile, per
            # program and process (one after the other would double the wait)
            for k in range(self.processes):
                if not self._stopping.is_set():
                    self._procs.append(self._spawn(k))
            results = [p.wait_ready(self.agent.name) for p in self._procs]
        except BaseException as e:  # noqa: BLE001 - reported by readiness
            if not self._stopping.is_set():
                log.exception("a worker process failed to start")
                self.error = e
        if self.error is not None or self._stopping.is_set():  # failed, or stop() came during the warm-up:
            for p in self._procs:  # close them all (stop() may not have seen the last one spawned)
                p.close(1.0)
            return
        self.warmup_result, costs = results[0]
        self.warmup_result = dict(self.warmup_result or {}, processes=self.processes)
        if costs and not self.costs:
            self.costs = costs
        for k in range(1, self.processes):
            t = threading.Thread(target=self._serve, args=(k,), name=f"sinvig-model-dispatch-{k}", daemon=True)
            self._threads.append(t)
            t.start()
        self.ready.set()
        self._serve(0)

    MAX_RESTARTS = 3  # failed restarts of one worker process in a row before the service is not ready

    def _restart(self, index: int) -> _WorkerProcess:
        """A fresh worker process in place of dead `index`; after MAX_RESTARTS failures in a row the
        batcher reports the error (readiness 503) and answers every query with it."""
        old = self._procs[index]
        log.error("model worker process %d is dead (exit code %s); starting it again", index, old.process.exitcode)
        old.close(1.0)
        for attempt in range(1, self.MAX_RESTARTS + 1):
            if self._stopping.is_set():
                raise RuntimeError("the model workers are stopping")
            fresh = self._spawn(index)
            self._procs[index] = fresh
            try:
                fresh.wait_ready(self.agent.name)
                return fresh
            except RuntimeError as e:
                log.error("restart %d of model worker process %d failed: %s", attempt, index, e)
                fresh.close(1.0)
                last = e
        self.error = RuntimeError(f"model worker process {index} failed to restart {self.MAX_RESTARTS} times: {last}")
        self.ready.clear()
        raise self.error

    def _remote(self, index: int) -> Callable[[list[Query]], list[tuple]]:
        """The `_actions` of worker process `index`. A dead process is started again before the next
        batch is sent; the batch it died with fails, and `_answer` retries its queries one by one (on
        the new process)."""
        def actions(batch: list[Query]) -> list[tuple]:
            if self.error is not None:
                raise self.error
            p = self._procs[index]
            if not p.alive():
                p = self._restart(index)
            return p.actions(batch, self.agent.image_size, self.batch_timeout_s)
        return actions

    def _run(self) -> None:
        if self.processes:
            return self._run_processes()
        try:
            self._warm_up()
        except BaseException as e:  # noqa: BLE001 - reported by readiness; the worker must not die silently
            log.exception("warm-up failed")
            self.error = e
            return
        self._placement = self._feature_placement()  # once, before other workers read it
        for k in range(1, self.workers):  # more workers: batches run concurrently (XLA runs a small
            # batch's ops mostly on its calling thread, so one worker leaves a CPU core idle)
            t = threading.Thread(target=self._serve, name=f"sinvig-model-worker-{k}", daemon=True)
            self._threads.append(t)
            t.start()
        self.ready.set()
        self._serve()

    def _serve(self, process: int | None = None) -> None:
        actions = self._actions if process is None else self._remote(process)
        while not self._stopping.is_set():
            try:
                first = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            batch = [first]
            deadline = time.perf_counter() + self.max_wait_s
            while len(batch) < self.max_batch:
                try:
                    batch.append(self._queue.get_nowait())
                    continue
                except queue.Empty:
                    pass
                left = deadline - time.perf_counter()
                if left <= 0 or self._arriving <= 0:
                    break
                try:
                    batch.append(self._queue.get(timeout=min(left, 0.001)))
                except queue.Empty:
                    pass
            batch = [q for q in batch if q.future.set_running_or_notify_cancel()]  # drops timed-out queries
            if batch:
                self._answer(batch, actions)

    def _warm_up(self) -> None:
        if self._warmup_fn is not None:
            self.warmup_result = {"custom": self._warmup_fn(self.agent)}
        elif self.warmup != "none":
            batches = (1,) if self.warmup == "single" else self.warmup_batches()
            timings: dict[tuple[str, int, int], float] = {}
            self.warmup_result = self.agent.warm_up(batch_sizes=batches, progress=log.info,
                                                    timings=timings if self.split and self.max_batch > 1 else None)
            log.info("warm-up: %d programs in %.1f s", self.warmup_result["programs"], self.warmup_result["seconds"])
            if timings and not self.costs:
                self._set_costs(timings)

    def _set_costs(self, timings: dict[tuple[str, int, int], float]) -> None:
        """Per role, each batch bucket's cost: its programs' seconds summed over the text lengths. A role
        without a timing for every bucket this batcher uses keeps padding to one bucket."""
        need = set(self.warmup_batches())
        costs: dict[str, dict[int, float]] = {}
        for (role, b, _), s in timings.items():
            if b in need:
                costs.setdefault(role, {}).setdefault(b, 0.0)
                costs[role][b] += float(s)
        self.costs = {r: c for r, c in costs.items() if set(c) == need}

    def plan(self, n: int, role: str) -> tuple[int, ...]:
        """The batch buckets that n rows of `role` ('image', 'stop', 'ask', 'ground') run as."""
        if self.split and role in self.costs and n > 1:
            return cheapest_cover(n, self.costs[role])
        full, rest = divmod(n, self.max_batch)
        return (self.max_batch,) * full + ((bucket(rest, self.agent.batch_buckets),) if rest else ())

    def _put(self, rows: np.ndarray) -> ImageFeatures:
        """Stacked host feature rows on the device, placed as the agent's own features are (committed to
        its device or not, as its weights are): jit keys its compiled programs on that too."""
        if self._placement is None:
            self._placement = self._feature_placement()
        return ImageFeatures(jax.device_put(rows, self._placement or None))

    def _feature_placement(self):
        feats = self.agent.image_features([_gray(self.agent.image_size)]).feats
        return feats.sharding if feats.committed else False

    def _answer(self, batch: list[Query], answer: Callable[[list[Query]], list[tuple]] | None = None) -> None:
        answer = answer or self._actions
        t0 = time.perf_counter()
        try:
            actions = answer(batch)
        except Exception as e:  # noqa: BLE001
            if len(batch) == 1:
                with self._stats_lock:
                    self.failed += 1
                batch[0].future.set_exception(e)
                return
            for q in batch:  # isolate the query that fails
                self._answer([q], answer)
            return
        model_s = time.perf_counter() - t0
        with self._stats_lock:
            self.batches += 1
            self.queries += len(batch)
            self.batch_sizes[len(batch)] += 1
            self.model_seconds += model_s
        for q, (kind, question, box, p, stopped_by, feats) in zip(batch, actions, strict=True):
            q.future.set_result(Action(kind, question, box, p, stopped_by, feats, t0 - q.enqueued, model_s,
                                       len(batch)))

    def _chunks(self, items: Sequence, role: str) -> list[tuple[list, list]]:
        """(part, rows) per call: `items` cut by `plan`, rows = the part padded to its bucket by
        repeating its first item."""
        out, start = [], 0
        for b in self.plan(len(items), role):
            part = list(items[start:start + b])
            if not part:
                break
            start += len(part)
            out.append((part, part + [part[0]] * (b - len(part))))
        return out

    def _call(self, fn, queries: Sequence[Query], role: str) -> list:
        """fn(images, requests, turns, features=...) over `queries`, as planned for `role`."""
        out: list = []
        for part, rows in self._chunks(queries, role):
            feats = self._put(np.stack([q.features for q in rows]))
            res = fn([q.image for q in rows], [q.request for q in rows], [q.turns for q in rows], features=feats)
            out.extend(res[:len(part)])
        return out

    def _actions(self, batch: list[Query]) -> list[tuple]:
        agent = self.agent
        missing = [q for q in batch if q.features is None]
        for part, rows in self._chunks(missing, "image"):  # no gather of a sub-batch
            feats = np.asarray(agent.image_features([q.image for q in rows]).feats)
            for q, row in zip(part, feats, strict=False):
                q.features = row
        p_yes = self._call(agent.stop_batch, batch, "stop")
        ask = [i for i, q in enumerate(batch) if q.kind == "step" and p_yes[i] < agent.stop_threshold
               and len(q.turns) < agent.max_turns]
        asked = set(ask)
        ground = [i for i in range(len(batch)) if i not in asked]
        questions = self._call(agent.ask_batch, [batch[i] for i in ask], "ask") if ask else []
        boxes = self._call(agent.ground_batch, [batch[i] for i in ground], "ground") if ground else []
        out: list[tuple] = [()] * len(batch)
        for i, question in zip(ask, questions, strict=True):
            out[i] = ("question", question, None, float(p_yes[i]), None, batch[i].features)
        for i, box in zip(ground, boxes, strict=True):
            q = batch[i]
            why = "request" if q.kind == "ground" else "predictor" if p_yes[i] >= agent.stop_threshold else "cap"
            out[i] = ("box", None, np.asarray(box, np.float32), float(p_yes[i]), why, q.features)
        return out
