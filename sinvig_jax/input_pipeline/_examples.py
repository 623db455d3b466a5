"""One record -> task examples: the prompt and target of each task (`_make_example`), every task at
once for evaluation (`expand_record`), one drawn by weight for training (`sample_example`).

A record without a target (target -1: captioning data such as coco_captions, a detection set, an
unlabeled self-play pool) gives the tasks that need no target (`TARGET_FREE`: caption, detection) that it
has the data for (`_applicable`), and no other; its examples' target_box is zeros. One that gives none of
the enabled tasks is rejected as unlabeled (`_Unlabeled`), so a pool put into a dialogue-only mixture by
mistake still fails loudly. A pool record with boxes and labels does train detection where detection is
enabled for its source: its boxes and labels are legitimate detection data, and the dialogue it lacks is
no part of that task (`config.data.source_tasks` keeps a source off detection).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from data_pipelines import records as rec_lib
from sinvig_jax import prompts
from sinvig_jax import tokenizer as tk
from sinvig_jax.images import record_image as _record_image
from sinvig_jax.input_pipeline._regions import _with_regions
from sinvig_jax.input_pipeline._tasks import TASK_IDS, _shapes, task_weights
from sinvig_jax.prompts import Task

# -- examples ------------------------------------------------------------------------------------

# The tasks whose prompt and target never mention the target object: a record without one gives these.
TARGET_FREE: tuple[Task, ...] = (Task.CAPTION, Task.DETECTION)


def _applicable(record: rec_lib.Record, task: Task) -> bool:
    """Whether the record has the data `task` needs (a target for all but TARGET_FREE, turns, ...)."""
    if record.target < 0 and task not in TARGET_FREE:
        return False
    if task in (Task.QUESTIONER, Task.ORACLE_ANSWER):
        return bool(record.turns)
    if task == Task.CAPTION:
        return bool(record.caption.strip())
    if task == Task.DETECTION:
        return len(record.boxes) > 0 and len(record.labels) == len(record.boxes) and all(
            str(x).strip() for x in record.labels)
    return True


def _check(record: rec_lib.Record, tasks: Iterable[Task]) -> None:
    """Raises InvalidRecordError (naming the record) unless it is valid training data for `tasks`: a
    labeled record with its request and dialogue, or one without a target that gives some of `tasks`
    (`_Unlabeled` otherwise)."""
    if record.target >= 0:
        record.validate(require_dialogue=True, check_image=False)
        return
    tasks = list(tasks)
    if not any(_applicable(record, t) for t in tasks):
        raise _Unlabeled(f"record {record.name}: unlabeled (target -1) and none of the enabled tasks "
                         f"{[t.value for t in tasks]} applies to it (without a target: "
                         f"{[t.value for t in TARGET_FREE]}, given a caption / labeled boxes)")
    record.validate(check_image=False)  # boxes, labels, sizes; no request or dialogue is read


class _Unlabeled(rec_lib.InvalidRecordError):
    pass


def _pad(ids: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros(n, np.int32)
    out[: len(ids)] = ids
    return out


def _make_example(record: rec_lib.Record, task: Task, k: int, image: np.ndarray, tok: tk.Tokenizer,
                  max_enc: int, max_dec: int) -> dict[str, np.ndarray]:
    """The example of `task` with k context turns (ignored where the task fixes it)."""
    turns = record.turns
    bins = None
    if record.target >= 0:
        try:
            bins = tk.box_to_bins(record.target_box, record.width, record.height)
        except tk.BoxError as e:
            raise rec_lib.InvalidRecordError(f"record {record.name}: target {e}") from e
    elif task not in TARGET_FREE:
        raise ValueError(f"record {record.name} has no target: no {task.value} example (see _applicable)")
    if task == Task.QUESTIONER:
        prompt = prompts.build_prompt(task, request=record.request, turns=turns[:k])
        target: Any = turns[k][0]
    elif task == Task.GUESSER:
        k = len(turns)
        prompt = prompts.build_prompt(task, request=record.request, turns=turns)
        target = bins
    elif task == Task.ORACLE_ANSWER:
        prompt = prompts.build_prompt(task, request=record.request, turns=turns[:k], question=turns[k][0],
                                      region_bins=bins)
        target = turns[k][1]
    elif task == Task.ORACLE_REQUEST:
        k = 0
        prompt = prompts.build_prompt(task, region_bins=bins)
        target = record.request
    elif task == Task.CAPTION:
        k = 0
        prompt = prompts.build_prompt(task)
        target = record.caption
    elif task == Task.STOP:
        prompt = prompts.build_prompt(task, request=record.request, turns=turns[:k])
        target = prompts.stop_target(k, len(turns))
    elif task == Task.DETECTION:
        k = 0
        prompt = prompts.build_prompt(task)
        try:
            all_bins = tk.boxes_to_bins(record.boxes, record.width, record.height)
        except tk.BoxError as e:
            raise rec_lib.InvalidRecordError(f"record {record.name}: a box {e}") from e
        target = prompts.detection_target(record.labels, all_bins)
    else:
        raise ValueError(f"unknown task {task}")
    enc = prompts.encode_prompt(tok, prompt, max_enc)
    dec = prompts.encode_target(tok, task, target, max_dec)
    dec_inputs = _pad(dec[:-1], max_dec)
    dec_targets = _pad(dec[1:], max_dec)
    return {
        "image": image,
        "enc_tokens": _pad(enc, max_enc),
        "dec_inputs": dec_inputs,
        "dec_targets": dec_targets,
        "dec_mask": (dec_targets != tk.PAD_ID).astype(np.float32),
        "task_id": np.int32(TASK_IDS[task]),
        "turn": np.int32(k),
        "target_box": np.zeros(4, np.float32) if bins is None else np.asarray(record.target_box, np.float32),
        "image_size": np.asarray([record.width, record.height], np.int32),
        "source_id": np.int32(-1),
        "record_index": np.int32(-1),
        "valid": np.bool_(True),
    }


def _regions(examples: list[dict[str, np.ndarray]], record: rec_lib.Record, tok: tk.Tokenizer,
             config) -> list[dict[str, np.ndarray]]:
    """`_with_regions` for a record with or without a target (`region_targets` gives target_cell -1
    without one, as every TARGET_FREE task's example has)."""
    return _with_regions(examples, record, tok, config)


def _expand(record: rec_lib.Record, tok: tk.Tokenizer, config, rng: np.random.Generator,
            tasks: Iterable[Task]) -> list[dict[str, np.ndarray]]:
    tasks = list(tasks)
    _check(record, tasks)
    size, max_enc, max_dec = _shapes(config)
    image = _record_image(record, size)
    n = len(record.turns)
    out = []
    for task in tasks:
        if not _applicable(record, task):
            continue
        if task == Task.STOP:
            ks = [n] + ([int(rng.integers(n))] if n else [])  # 'yes' on the full dialogue, 'no' on a prefix
        elif task in (Task.QUESTIONER, Task.ORACLE_ANSWER):
            ks = [int(rng.integers(n))]
        else:
            ks = [n]
        out += [_make_example(record, task, k, image, tok, max_enc, max_dec) for k in ks]
    return _regions(out, record, tok, config)


def expand_record(record: rec_lib.Record, tokenizer: tk.Tokenizer, config,
                  rng: np.random.Generator) -> list[dict[str, np.ndarray]]:
    """Every enabled task's example of one record that applies to it (stop: 'yes' and, with turns,
    'no'; a record without a target: its caption / detection examples alone).

    Raises records.InvalidRecordError (naming the record) for invalid records and for unlabeled ones
    that give none of the enabled tasks.
    """
    return _expand(record, tokenizer, config, rng, task_weights(config))


def sample_example(record: rec_lib.Record, tokenizer: tk.Tokenizer, config, rng: np.random.Generator,
                   weights: Mapping[Task, float] | None = None) -> dict[str, np.ndarray] | None:
    """ONE example of a record, its task drawn by weight among the applicable tasks (training).

    Returns None when no enabled task applies to a labeled record; raises InvalidRecordError like
    `expand_record` (an unlabeled record that gives no enabled task included).
    """
    weights = task_weights(config) if weights is None else weights
    _check(record, weights)
    tasks = [t for t in weights if _applicable(record, t)]
    if not tasks:
        return None
    p = np.asarray([weights[t] for t in tasks])
    task = tasks[int(rng.choice(len(tasks), p=p / p.sum()))]
    n = len(record.turns)
    if task in (Task.QUESTIONER, Task.ORACLE_ANSWER):
        k = int(rng.integers(n))
    elif task == Task.STOP and n and rng.random() < 0.5:
        k = int(rng.integers(n))  # 'no'
    else:
        k = n
    size, max_enc, max_dec = _shapes(config)
    ex = _make_example(record, task, k, _record_image(record, size), tokenizer, max_enc, max_dec)
    return _regions([ex], record, tokenizer, config)[0]
