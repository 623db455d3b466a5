"""Metrics to JSONL (`metrics.jsonl`) and TensorBoard event files in the workdir, from process 0."""

from __future__ import annotations

import json
import logging
import os
import time
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

JSONL = "metrics.jsonl"


class MetricWriter:
    """Appends rows to WORKDIR/metrics.jsonl and scalars to WORKDIR/tensorboard.

    `resume_step`: the step a resumed run restarts after (its checkpoint's). The rows of later steps were
    written by a run that stopped before saving them and are about to be written again: they are removed
    from metrics.jsonl (an atomic rewrite) and TensorBoard is told to purge them, so every step has the
    rows of one run only. None keeps every row (a writer whose steps never repeat)."""

    def __init__(self, workdir: str, *, enabled: bool = True, resume_step: int | None = None):
        self.enabled = enabled
        if not enabled:
            return
        os.makedirs(workdir, exist_ok=True)
        path = os.path.join(workdir, JSONL)
        if resume_step is not None:
            drop_rows_after(path, resume_step)
        self._jsonl = open(path, "a", buffering=1)
        from tensorboardX import SummaryWriter

        purge = {} if resume_step is None else {"purge_step": int(resume_step) + 1}
        self._tb = SummaryWriter(os.path.join(workdir, "tensorboard"), **purge)

    def write(self, step: int, metrics: dict[str, Any]) -> None:
        if not self.enabled:
            return
        clean = {k: float(np.asarray(v)) for k, v in metrics.items()}
        self._jsonl.write(json.dumps({"step": int(step), "time": time.time(), **clean}) + "\n")
        for k, v in clean.items():
            self._tb.add_scalar(k, v, int(step))

    def close(self) -> None:
        if self.enabled:
            self._jsonl.close()
            self._tb.close()


def drop_rows_after(path: str, step: int) -> int:
    """Rewrites the JSONL file at `path` (atomically) without its rows of steps after `step`, and without a
    torn last line (a write the kill cut short); returns how many lines went. No file: nothing to do."""
    if not os.path.exists(path):
        return 0
    with open(path, encoding="utf-8", errors="replace") as f:
        lines = f.readlines()
    kept = []
    for line in lines:
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut short by the kill
        if isinstance(row, dict) and int(row.get("step", 0)) <= step:
            kept.append(line if line.endswith("\n") else line + "\n")
    dropped = len(lines) - len(kept)
    if dropped:
        from data_pipelines.records import remove_stale_temps

        remove_stale_temps(path)
        tmp = f"{path}.tmp-{os.getpid()}"
        with open(tmp, "w", encoding="utf-8") as f:
            f.writelines(kept)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        log.info("%s: dropped %d rows after step %d (written by a run that stopped before saving them)",
                 path, dropped, step)
    return dropped


def read_jsonl(path: str) -> list[dict[str, Any]]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]
