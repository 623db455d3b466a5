"""A persistent prompt -> completion cache in front of any backend, so a resumed run asks nothing twice.

    llm = cached(make("local"), "WORKDIR/llm_cache")
    llm.complete(prompts, max_tokens=128)     # only the prompts never answered before reach the backend
    llm.hits, llm.misses

The key is the sha256 of (backend name, which includes the model's identity; the messages, with each image's
bytes replaced by their sha256; max_tokens; temperature; seed). Entries live in one SQLite file
(`completions.sqlite` in the directory) in WAL mode: each `complete` call sends its misses to the backend in
one batched call and stores their completions in one transaction, so a crash or kill keeps every batch that
was committed before it and never leaves a half-written one. Several processes (shards) may share one
directory: SQLite serialises their writes.
"""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import threading
import time
from collections.abc import Sequence
from typing import Any

from sinvig_jax.llm.base import LLM, Message, Prompt, as_messages

FILENAME = "completions.sqlite"
_KEY_VERSION = 1
_LOOKUP_CHUNK = 500  # SQLite's limit on host parameters is 999 in old builds


def _portable(messages: Sequence[Message]) -> list[dict[str, Any]]:
    """Messages as JSON-able data, each image's bytes replaced by their sha256 digest."""
    out = []
    for m in messages:
        content = m["content"]
        if not isinstance(content, str):
            content = [
                {"type": "image", "sha256": hashlib.sha256(bytes(p["image"])).hexdigest()}
                if p.get("type") == "image" else dict(p)
                for p in content
            ]
        out.append({"role": m["role"], "content": content})
    return out


def request_json(backend: str, prompt: Prompt, max_tokens: int, temperature: float, seed: int) -> str:
    """The canonical JSON of one request (what the key hashes; stored beside the completion, for reading)."""
    return json.dumps({"v": _KEY_VERSION, "backend": backend, "messages": _portable(as_messages(prompt)),
                       "max_tokens": int(max_tokens), "temperature": float(temperature), "seed": int(seed)},
                      sort_keys=True, ensure_ascii=False, separators=(",", ":"))


def cache_key(backend: str, prompt: Prompt, max_tokens: int, temperature: float, seed: int) -> str:
    return hashlib.sha256(request_json(backend, prompt, max_tokens, temperature, seed).encode("utf-8")).hexdigest()


class CachedLLM(LLM):
    """`llm` behind a persistent completion cache (see the module docstring)."""

    def __init__(self, llm: LLM, directory: str):
        os.makedirs(directory, exist_ok=True)
        self.llm = llm
        self.name, self.accepts_images = llm.name, llm.accepts_images
        self.path = os.path.join(directory, FILENAME)
        self.hits = 0  # prompts answered from the store
        self.misses = 0  # distinct requests sent to the backend (a prompt repeated in one batch is sent once)
        self._lock = threading.Lock()
        try:
            self._db = sqlite3.connect(self.path, timeout=60.0, isolation_level=None, check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")  # WAL + NORMAL: a process crash loses no commit
            self._db.execute("CREATE TABLE IF NOT EXISTS completions (key TEXT PRIMARY KEY, request TEXT NOT NULL,"
                             " completion TEXT NOT NULL, created REAL NOT NULL)")
        except sqlite3.DatabaseError as e:
            raise ValueError(f"the completion cache is not a readable SQLite file: {e} ({self.path})") from e

    def __len__(self) -> int:
        with self._lock:
            return self._db.execute("SELECT COUNT(*) FROM completions").fetchone()[0]

    def _lookup(self, keys: list[str]) -> dict[str, str]:
        found: dict[str, str] = {}
        for i in range(0, len(keys), _LOOKUP_CHUNK):
            chunk = keys[i : i + _LOOKUP_CHUNK]
            rows = self._db.execute(f"SELECT key, completion FROM completions WHERE key IN "
                                    f"({','.join('?' * len(chunk))})", chunk).fetchall()
            found.update(rows)
        return found

    def _store(self, rows: list[tuple[str, str, str, float]]) -> None:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                self._db.executemany("INSERT OR REPLACE INTO completions VALUES (?, ?, ?, ?)", rows)
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    def complete(self, prompts: Sequence[Prompt], *, max_tokens: int = 256, temperature: float = 0.0,
                 seed: int = 0) -> list[str]:
        requests = [request_json(self.name, p, max_tokens, temperature, seed) for p in prompts]
        keys = [hashlib.sha256(r.encode("utf-8")).hexdigest() for r in requests]
        with self._lock:
            found = self._lookup(list(dict.fromkeys(keys)))
        todo = {}  # key -> index of its first prompt, in order
        for i, k in enumerate(keys):
            if k not in found and k not in todo:
                todo[k] = i
        if todo:
            texts = self.llm.complete([prompts[i] for i in todo.values()], max_tokens=max_tokens,
                                      temperature=temperature, seed=seed)
            if len(texts) != len(todo):
                raise RuntimeError(f"backend {self.name} returned {len(texts)} completions for {len(todo)} prompts")
            now = time.time()
            self._store([(k, requests[i], t, now) for (k, i), t in zip(todo.items(), texts, strict=True)])
            found.update(zip(todo, texts, strict=True))
        self.hits += sum(1 for k in keys if k not in todo)
        self.misses += len(todo)
        return [found[k] for k in keys]

    def close(self) -> None:
        with self._lock:
            self._db.close()
        self.llm.close()


def cached(llm: LLM, directory: str) -> CachedLLM:
    """`llm` behind the completion cache stored in `directory` (created if missing)."""
    return CachedLLM(llm, directory)
