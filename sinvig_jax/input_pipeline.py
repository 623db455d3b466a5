"""The grain input pipeline: Record files -> task examples -> model batches (fixed or length-bucketed shapes).

One dialogue record becomes task examples (prompt formats live in `sinvig_jax.prompts`):

| task           | context / region                                  | target               |
|----------------|---------------------------------------------------|----------------------|
| questioner     | request + turns[:k], k ~ U[0, T)                  | question k           |
| guesser        | request + all T turns                             | 4 bins of the target |
| oracle_answer  | request + turns[:k] + question k, target region   | answer k             |
| oracle_request | target region                                     | the request          |
| caption        | (none)                                            | caption (if any)     |
| stop           | request + turns[:k]: k = T ('yes') or k < T ('no')| 'yes' / 'no'         |

Bins come from `tokenizer.box_to_bins` with the ORIGINAL image size. Records without turns give no
questioner / oracle_answer / stop-'no' examples; unlabeled records (target -1) are not training data.

Task weights (`config.data.tasks`, {task: weight}) are RELATIVE SAMPLING WEIGHTS: every visit of a
record in training yields ONE example whose task is drawn with probability proportional to its
weight among the tasks that record supports (stop then picks 'yes' / 'no' with equal odds when the
record has turns). One example per record visit keeps the pipeline 1:1 (random access, exact
mixture proportions, cheap checkpoints) and never puts several examples of one image in a batch.
Weight 0 disables a task. `expand_record` instead returns every enabled task's example at once
(stop: both 'yes' and 'no'); evaluation uses that form.

Horizontal flips (`data.hflip` = p, training only; 0 by default): with probability p an example's
record is mirrored first (`hflip_record`): the image, every box, and the words left / right /
leftmost / rightmost in the request, the turns and the caption (not their non-spatial senses: "right
now", "sounds right"), as referring-expression training usually augments. The scene graph in
`meta` stays in the original frame (nothing here reads its geometry); `meta["hflip"]` marks the copy.

All randomness of an example (task, turn k, flip) is drawn from `np.random.default_rng((seed,
crc32(source), epoch, record_index))`, so it is the same whatever the worker count or host.

Mixture (`config.data.mixture`, {record file stem in data.dir: weight}): weights are EPOCHS PER
ROUND (paper: generated data 1.0, other sources 0.1); weight 0 disables a source. Each source is
shuffled with a fresh permutation per epoch (seeded by (shuffle_seed, source, epoch)), and the
sources are interleaved by `grain.MapDataset.mix` with proportions w_i * len_i, so a round of
sum_i w_i * len_i examples holds w_i * len_i examples of source i. Each process takes the strided
shard `mixed[process_index::process_count]` (disjoint, global_batch / process_count examples per
batch); with `num_workers > 0` grain's `mp_prefetch` spreads that shard over worker processes.

Batch dict (numpy; leading dim B = per-process batch, or the eval batch):

  image         float32 [B, S, S, 3]  in [-1, 1]; warped (aspect not kept) to S = model.image_size,
                                      bilinear, as TiO does
  enc_tokens    int32   [B, L]        encoder text ids, 0 = pad; L = model.max_enc_text_len (or the
                                      batch's encoder bucket, below)
  dec_inputs    int32   [B, T]        <s> target, 0 = pad; T = model.max_dec_len (or the batch's
                                      decoder bucket)
  dec_targets   int32   [B, T]        target </s> (dec_inputs shifted left), 0 = ignore
  dec_mask      float32 [B, T]        1.0 where dec_targets is a real token (loss weights)
  task_id       int32   [B]           index into TASKS (prompts.Task order)
  turn          int32   [B]           k: Q/A turns in the context (guesser: T; oracle_request,
                                      caption: 0)
  target_box    float32 [B, 4]        target box, pixel xyxy of the ORIGINAL image
  image_size    int32   [B, 2]        original (width, height): bins_to_box(bins, *image_size)
  source_id     int32   [B]           index into the enabled mixture sources (sorted by name)
  record_index  int32   [B]           index of the record in its file
  valid         bool    [B]           False only for padding rows of eval batches

Length buckets (training only; off by default): with `data.bucket_window` = W > 0 and
`data.length_buckets` / `data.dec_length_buckets` (encoder / decoder sizes, e.g. (16, 32, 48, 64) and
(8,); the model maximum is always added, an empty list keeps that side at its maximum), each
process reads windows of W batches' examples, sorts a window by (decoder bucket, encoder length)
(stable), cuts it into W batches, emits them in an order shuffled per window (seeded by shuffle_seed
and the window number), and cuts each batch's enc_tokens to the smallest encoder size >= its longest
prompt and dec_inputs / dec_targets / dec_mask to the smallest decoder size >= its longest target. The
tasks are mixed in every batch, so padding to each batch's longest row alone would save little; sorting
a window groups short prompts and targets together. The examples are those of the unbucketed stream,
W batches at a time in another order, none cut. Needs process_count == 1 for now. Every (encoder,
decoder) pair of sizes is a batch shape, so one compile of the train step; `data.batch_shapes`
(optional, pairs of those sizes) keeps only the listed pairs and the maximal one, each batch taking the
smallest listed pair that holds its two buckets (least enc + dec, then least enc): rare pairs then pad
into a common one instead of costing a compile each.

Invalid records (undecodable bytes or image, image size mismatch, box outside the image, empty
request or turn) and unlabeled ones are skipped, logged with the record's name and counted;
`TrainIterator.counters` holds {'examples', 'invalid', 'unlabeled', 'no_task'} ('no_task': a valid
record none of whose enabled tasks applies, e.g. only questioner enabled and no turns). A source none of
whose records gives an example is an error naming it (`NoValidRecordError`), raised once every record
of it was read and skipped (or, where a process sees a shard of the source, after a bound of draws),
instead of a run that skips forever without a batch. A truncated or corrupt source file is an error
naming the file (records.RecordFileError).

Checkpointing: `TrainIterator` is a `grain.DatasetIterator`; `get_state()` is a JSON-able dict
(grain's own state plus the counters) and `set_state()` restores it, so resuming yields exactly the
batch that would have come next (same config, process count and num_workers). With length buckets the
state is the parent's state at the start of the current window plus the number of its batches already
emitted; restoring re-reads that window. The counters then count a window's skipped records with its
first emitted batch (exact at window ends, ahead by at most one window in between). With orbax use grain's
handler: `ocp.args.Composite(..., data=grain.checkpoint.CheckpointSave(it))` to save and
`grain.checkpoint.CheckpointRestore(it)` to restore into a freshly made iterator.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import re
import sys
import zlib
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import grain
import numpy as np

from data_pipelines import records as rec_lib
from data_pipelines.dialogue_meta import answer_kind
from sinvig_jax import prompts
from sinvig_jax import tokenizer as tk
from sinvig_jax.constants import RELATION_RANKS
from sinvig_jax.fingerprint import FINGERPRINT_BLOCK, FINGERPRINT_BLOCKS, file_fingerprint  # noqa: F401 (re-exported)
from sinvig_jax.images import preprocess_image  # noqa: F401 (re-exported: its old home)
from sinvig_jax.images import record_image as _record_image
from sinvig_jax.prompts import Task

log = logging.getLogger(__name__)

TASKS: tuple[Task, ...] = tuple(Task)
TASK_IDS: dict[Task, int] = {t: i for i, t in enumerate(TASKS)}
COUNTER_NAMES = ("examples", "invalid", "unlabeled", "no_task")
_COUNTS_KEY = "_counts"  # per-batch rejection counts, popped by TrainIterator
_REJECT_KEY = "_reject"
_LOG_FIRST = 100  # log every rejection up to this many per process, then every 1000th


# -- horizontal flips ----------------------------------------------------------------------------

_MIRRORED = {"left": "right", "right": "left", "leftmost": "rightmost", "rightmost": "leftmost"}
# "right" as in "right now", "right away", "that sounds right", "all right", "that's right" is not a side
_SIDE_WORD = re.compile(r"\b(leftmost|rightmost|left|(?<!sounds )(?<!that's )(?<!thats )(?<!all )(?<!is )"
                        r"right(?! now)(?! away))\b", re.IGNORECASE)


def mirror_text(text: str) -> str:
    """`text` as said about the mirrored image: left <-> right, leftmost <-> rightmost (case kept)."""
    def swap(m: re.Match) -> str:
        word = m.group(1)
        out = _MIRRORED[word.lower()]
        return out.upper() if word.isupper() else out.capitalize() if word[0].isupper() else out
    return _SIDE_WORD.sub(swap, text)


def hflip_record(record: rec_lib.Record) -> rec_lib.Record:
    """The record of the mirrored image: boxes x -> width - x, side words swapped (`mirror_text`).
    The image bytes stay as stored; decode with `_record_image(..., flipped=True)`."""
    boxes = record.boxes.copy()
    boxes[:, 0] = record.width - record.boxes[:, 2]
    boxes[:, 2] = record.width - record.boxes[:, 0]
    meta = dict(record.meta) if isinstance(record.meta, dict) else {}
    meta["hflip"] = not meta.get("hflip", False)
    return dataclasses.replace(record, boxes=boxes, request=mirror_text(record.request),
                               turns=[(mirror_text(q), mirror_text(a)) for q, a in record.turns],
                               caption=mirror_text(record.caption), meta=meta)


# -- examples ------------------------------------------------------------------------------------


def _shapes(config) -> tuple[int, int, int]:
    m = config.model
    return int(m.image_size), int(m.max_enc_text_len), int(m.max_dec_len)


def _source_tasks(config) -> dict[str, Any]:
    return dict(config.data.get("source_tasks", None) or {})


def task_weights(config, source: str | None = None) -> dict[Task, float]:
    """Enabled tasks with their weights (unknown names raise ValueError): `config.data.tasks`, or for
    a mixture `source` listed in `config.data.source_tasks` that source's own task weights (e.g. a
    referring-expression set used for grounding only)."""
    where, tasks = "config.data.tasks", config.data.tasks
    per_source = _source_tasks(config)
    if source is not None and source in per_source:
        where, tasks = f"config.data.source_tasks.{source}", per_source[source]
    out = {}
    for name, w in dict(tasks).items():
        try:
            task = Task(name)
        except ValueError:
            raise ValueError(f"{where}: unknown task {name!r}; expected one of "
                             f"{[t.value for t in Task]}") from None
        if float(w) < 0:
            raise ValueError(f"{where}.{name}: negative weight {w}")
        if float(w) > 0:
            out[task] = float(w)
    return out


def trained_tasks(config) -> list[Task]:
    """The tasks some mixture source trains (`task_weights` of config.data.tasks and of every
    config.data.source_tasks entry), in TASKS order."""
    trained = set(task_weights(config)).union(*(task_weights(config, s) for s in _source_tasks(config)))
    return [t for t in Task if t in trained]


def _applicable(record: rec_lib.Record, task: Task) -> bool:
    if task in (Task.QUESTIONER, Task.ORACLE_ANSWER):
        return bool(record.turns)
    if task == Task.CAPTION:
        return bool(record.caption.strip())
    if task == Task.DETECTION:
        return len(record.boxes) > 0 and len(record.labels) == len(record.boxes) and all(
            str(x).strip() for x in record.labels)
    return True


def _check(record: rec_lib.Record) -> None:
    """Raises InvalidRecordError (naming the record) unless it is labeled, valid training data."""
    if record.target < 0:
        raise _Unlabeled(f"record {record.name}: unlabeled (target -1), not training data")
    record.validate(require_dialogue=True, check_image=False)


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
    try:
        bins = tk.box_to_bins(record.target_box, record.width, record.height)
    except tk.BoxError as e:
        raise rec_lib.InvalidRecordError(f"record {record.name}: target {e}") from e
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
        "target_box": np.asarray(record.target_box, np.float32),
        "image_size": np.asarray([record.width, record.height], np.int32),
        "source_id": np.int32(-1),
        "record_index": np.int32(-1),
        "valid": np.bool_(True),
    }


REGION_WORDS = 4  # word pieces kept per object in the region targets
REGION_KEYS = ("region_words", "region_bins", "target_cell", "region_cands")  # batch fields with model.region_heads
RELATION_KEYS = ("region_rank", "region_near")  # and with model.relation_head (`relation_targets`)
NEAR_WORDS = ("labels", "descriptions")  # what names a landmark in the near targets (config.data.near_words)
# Tasks whose prompt singles out the target (by dialogue or by region): they get a target_cell.
POINTER_TASKS = (Task.GUESSER, Task.ORACLE_ANSWER, Task.ORACLE_REQUEST)
# Tasks whose prompt holds the request and a dialogue prefix: they get that prefix's candidate cells.
CANDIDATE_TASKS = (Task.GUESSER, Task.QUESTIONER, Task.STOP, Task.ORACLE_ANSWER)


def image_grid(model_config) -> int:
    """Side of the image-token grid (as models.resnet: stride 4 * 2 ** (stages - 1); JAX-free here)."""
    return int(model_config.image_size) // (4 * 2 ** (int(model_config.resnet_stages) - 1))


def object_descriptions(record: rec_lib.Record) -> list[str]:
    """A short description per box: 'colour category' where the record's metadata carries the
    objects' attributes (the tabletop scene graph), else its label ('' where unknown)."""
    objects = (record.meta.get("scene") or {}).get("objects") if isinstance(record.meta, dict) else None
    if objects and len(objects) == len(record.boxes) and all("colour" in o and "category" in o for o in objects):
        return [f"{o['colour']} {o['category']}" for o in objects]
    return [str(x) for x in record.labels] if len(record.labels) == len(record.boxes) else [""] * len(record.boxes)


def _centre(box, record: rec_lib.Record, grid: int) -> tuple[float, float]:
    """A pixel box's centre (x, y) in grid-cell units."""
    return (box[0] + box[2]) / 2 / record.width * grid, (box[1] + box[3]) / 2 / record.height * grid


def _cell(box, record: rec_lib.Record, grid: int) -> int:
    """Row-major grid cell of a pixel box's centre."""
    cx, cy = _centre(box, record, grid)
    return min(max(int(cy), 0), grid - 1) * grid + min(max(int(cx), 0), grid - 1)


def cell_objects(record: rec_lib.Record, grid: int) -> np.ndarray:
    """int [grid*grid]: the index of the object whose box centre falls in each cell (row-major, like
    the image tokens; -1 = none). Where several centres share a cell, the one nearest the cell's
    centre wins (the first of equals)."""
    owner = np.full(grid * grid, -1, np.int64)
    best = np.full(grid * grid, np.inf)
    for i, box in enumerate(np.asarray(record.boxes, np.float64).reshape(-1, 4)):
        cell = _cell(box, record, grid)
        cx, cy = _centre(box, record, grid)
        d = (cx - cell % grid - 0.5) ** 2 + (cy - cell // grid - 0.5) ** 2
        if d < best[cell]:
            best[cell], owner[cell] = d, i
    return owner


def dialogue_candidates(record: rec_lib.Record, k: int) -> list[int] | None:
    """The objects (indices into record.boxes) still consistent with the request and the first k
    answers, where the record's meta carries them: the tabletop world's `candidates0` (k = 0) and
    `dialogue[k-1].after`. None where it does not, or where its `dialogue` does not have one entry
    per turn (a writer that changes a record's dialogue must drop these fields).

    Raises InvalidRecordError for candidates that are not indices of the record's boxes.
    """
    meta = record.meta if isinstance(record.meta, dict) else {}
    dialogue = meta.get("dialogue")
    if "candidates0" not in meta or not isinstance(dialogue, list) or len(dialogue) != len(record.turns):
        return None
    if not 0 <= k <= len(dialogue):
        raise ValueError(f"record {record.name}: {k} turns asked for, it has {len(dialogue)}")
    cands = meta["candidates0"] if k == 0 else (dialogue[k - 1] or {}).get("after")
    if cands is None:
        return None
    n = len(record.boxes)
    if not all(isinstance(i, int) and 0 <= i < n for i in cands):
        raise rec_lib.InvalidRecordError(f"record {record.name}: candidates {cands} after {k} turns are not "
                                         f"indices of its {n} boxes")
    return list(cands)


def candidate_cells(record: rec_lib.Record, owner: np.ndarray, k: int) -> np.ndarray:
    """int32 [grid*grid] for the region heads' candidate head: 1 where the cell's object (`owner`, from
    `cell_objects`) is still a candidate after k turns (`dialogue_candidates`), 0 where it is ruled
    out, -1 where the cell holds no object or the record carries no candidates."""
    out = np.full(owner.shape, -1, np.int32)
    cands = dialogue_candidates(record, k)
    if cands is not None:
        has = owner >= 0
        out[has] = np.isin(owner[has], cands).astype(np.int32)
    return out


def region_targets(record: rec_lib.Record, tok: tk.Tokenizer, grid: int,
                   max_words: int = REGION_WORDS, owner: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Dense grounding targets per image-grid cell (row-major, like the image tokens), for the
    model's region heads (train.region_loss):

      region_words  int32 [grid*grid, max_words]  word pieces of the object whose box centre falls
                                                  in the cell (0 = none / padding)
      region_bins   int32 [grid*grid, 4]          that object's location bins x0 y0 x1 y1 (-1 = no object)
      target_cell   int32 []                      the cell of the target's box centre
      region_cands  int32 [grid*grid]             all -1 here; `_with_regions` sets each example's
                                                  `candidate_cells` by its task and dialogue prefix

    Which object a cell holds is `cell_objects` (or `owner`, its result when the caller has it).
    Objects with no description keep their box (bins) and no words.
    """
    n = grid * grid
    words = np.zeros((n, max_words), np.int32)
    bins = np.full((n, 4), -1, np.int32)
    boxes = np.asarray(record.boxes, np.float64).reshape(-1, 4)
    descriptions = object_descriptions(record)
    owner = cell_objects(record, grid) if owner is None else owner
    held = owner >= 0
    try:
        bins[held] = tk.boxes_to_bins(boxes[owner[held]], record.width, record.height)
    except tk.BoxError as e:
        raise rec_lib.InvalidRecordError(f"record {record.name}: a box {e}") from e
    for cell in np.flatnonzero(held):
        d = descriptions[owner[cell]]
        ids = tok.encode(d)[:max_words] if d.strip() else []
        words[cell, : len(ids)] = ids
    return {"region_words": words, "region_bins": bins, "target_cell": np.int32(_cell(record.target_box, record, grid)),
            "region_cands": np.full(n, -1, np.int32)}


def relation_targets(record: rec_lib.Record, tok: tk.Tokenizer, owner: np.ndarray,
                     max_words: int = REGION_WORDS, near_words: str = "labels") -> dict[str, np.ndarray]:
    """Per grid cell, relations of its object (`owner`, from `cell_objects`) to the other objects,
    from the boxes and labels alone (any detection annotation has them), for the relation head
    (model.relation_head):

      region_rank  int32 [grid*grid, 2]          the object's rank among the objects of its label,
                                                 ordered by box centre x from the left and from the
                                                 right, 0-based and capped at RELATION_RANKS - 1
                                                 ("the second cup from the left"; ties by index);
                                                 -1 where the cell holds no object or the record
                                                 has no labels
      region_near  int32 [grid*grid, max_words]  word pieces of the labels of the objects to which
                                                 it is the nearest object of its label ("the cup
                                                 near the bowl": box centres, ties by index; 0 =
                                                 none / padding)

    near_words 'descriptions' names those objects by `object_descriptions` instead ('black ball'
    where the tabletop scene graph has colours, the label elsewhere), so that where two balls lie on
    the table the cup near the black one and the cup near the purple one have different targets
    ("the cup closest to the black ball"), as the questions name a landmark by its shortest unique
    phrase. Their pieces fill max_words in the order of the landmarks' indices.
    """
    if near_words not in NEAR_WORDS:
        raise ValueError(f"config.data.near_words must be one of {NEAR_WORDS}, got {near_words!r}")
    n = owner.shape[0]
    rank = np.full((n, 2), -1, np.int32)
    near = np.zeros((n, max_words), np.int32)
    boxes = np.asarray(record.boxes, np.float64).reshape(-1, 4)
    labels = [str(x).strip() for x in record.labels]
    if len(labels) != len(boxes) or not len(boxes):
        return {"region_rank": rank, "region_near": near}
    centres = np.stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2], -1)
    obj_rank = np.zeros((len(boxes), 2), np.int64)
    nearest_to: list[list[int]] = [[] for _ in boxes]  # object -> the objects it is the nearest of its label to
    for label in set(labels):
        same = [i for i, x in enumerate(labels) if x == label]
        for r, i in enumerate(sorted(same, key=lambda i: (centres[i, 0], i))):
            obj_rank[i] = min(r, RELATION_RANKS - 1), min(len(same) - 1 - r, RELATION_RANKS - 1)
        for j in range(len(boxes)):  # landmark j: the nearest object of this label, j itself aside
            pool = [i for i in same if i != j]
            if pool:
                d = np.hypot(*(centres[pool] - centres[j]).T)
                nearest_to[pool[int(np.lexsort((pool, d))[0])]].append(j)
    names = object_descriptions(record) if near_words == "descriptions" else labels
    names = [str(x).strip() or y for x, y in zip(names, labels, strict=True)]  # no description: the label
    pieces = {x: tok.encode(x) if x else [] for x in set(names)}
    held = np.flatnonzero(owner >= 0)
    rank[held] = obj_rank[owner[held]]
    for cell in held:
        ids = list(dict.fromkeys(t for j in nearest_to[owner[cell]] for t in pieces[names[j]]))[:max_words]
        near[cell, : len(ids)] = ids
    return {"region_rank": rank, "region_near": near}


def _with_regions(examples: list[dict[str, np.ndarray]], record: rec_lib.Record, tok: tk.Tokenizer,
                  config) -> list[dict[str, np.ndarray]]:
    """Adds `region_targets` to each example when the model has region heads (target_cell -1 for
    tasks whose prompt does not single out the target: questioner, stop, caption, detection;
    region_cands -1 for tasks whose prompt holds no dialogue prefix: oracle_request, caption,
    detection)."""
    if examples and config.model.get("region_heads", False):
        grid = image_grid(config.model)
        owner = cell_objects(record, grid)
        regions = region_targets(record, tok, grid, owner=owner)
        if config.model.get("relation_head", False):
            regions.update(relation_targets(record, tok, owner, near_words=config.data.get("near_words", "labels")))
        for ex in examples:
            ex.update(regions)
            task = TASKS[int(ex["task_id"])]
            if task not in POINTER_TASKS:
                ex["target_cell"] = np.int32(-1)
            if task in CANDIDATE_TASKS:
                ex["region_cands"] = candidate_cells(record, owner, int(ex["turn"]))
    return examples


def _expand(record: rec_lib.Record, tok: tk.Tokenizer, config, rng: np.random.Generator,
            tasks: Iterable[Task]) -> list[dict[str, np.ndarray]]:
    _check(record)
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
    return _with_regions(out, record, tok, config)


def expand_record(record: rec_lib.Record, tokenizer: tk.Tokenizer, config,
                  rng: np.random.Generator) -> list[dict[str, np.ndarray]]:
    """Every enabled task's example of one labeled record (stop: 'yes' and, with turns, 'no').

    Raises records.InvalidRecordError (naming the record) for invalid or unlabeled records.
    """
    return _expand(record, tokenizer, config, rng, task_weights(config))


def has_negative_answer(record: rec_lib.Record) -> bool:
    """Whether some turn answers a yes/no question with 'no', by the tabletop world's meta
    (`tabletop.semantics.answer_kind`); False for records without it."""
    meta = record.meta if isinstance(record.meta, dict) else {}
    return any(answer_kind(turn) == "no" for turn in meta.get("dialogue") or ())


def sample_example(record: rec_lib.Record, tokenizer: tk.Tokenizer, config, rng: np.random.Generator,
                   weights: Mapping[Task, float] | None = None) -> dict[str, np.ndarray] | None:
    """ONE example of a record, its task drawn by weight among the applicable tasks (training).

    Returns None when no enabled task applies; raises InvalidRecordError like `expand_record`.
    """
    weights = task_weights(config) if weights is None else weights
    _check(record)
    tasks = [t for t in weights if _applicable(record, t)]
    if not tasks:
        return None
    p_flip = float(config.data.get("hflip", 0.0))
    if not 0.0 <= p_flip <= 1.0:
        raise ValueError(f"config.data.hflip must be a probability in [0, 1], got {p_flip}")
    flipped = bool(p_flip) and rng.random() < p_flip  # no draw at 0: the unflipped streams stay as they were
    if flipped:
        record = hflip_record(record)
    p = np.asarray([weights[t] for t in tasks])
    negation = float(config.data.get("negation_guesser_weight", 1.0))
    if negation <= 0:
        raise ValueError(f"config.data.negation_guesser_weight must be > 0, got {negation}")
    if negation != 1.0 and Task.GUESSER in tasks and has_negative_answer(record):
        p[tasks.index(Task.GUESSER)] *= negation
    task = tasks[int(rng.choice(len(tasks), p=p / p.sum()))]
    n = len(record.turns)
    if task in (Task.QUESTIONER, Task.ORACLE_ANSWER):
        k = int(rng.integers(n))
    elif task == Task.STOP and n and rng.random() < 0.5:
        k = int(rng.integers(n))  # 'no'
    else:
        k = n
    size, max_enc, max_dec = _shapes(config)
    ex = _make_example(record, task, k, _record_image(record, size, flipped), tokenizer, max_enc, max_dec)
    return _with_regions([ex], record, tokenizer, config)[0]


def _source_key(name: str) -> int:
    return zlib.crc32(name.encode())


# -- the training pipeline -----------------------------------------------------------------------


def mixture_sources(config) -> list[tuple[str, float, str]]:
    """Enabled (name, epochs per round, path) of `config.data.mixture`, sorted by name."""
    out = []
    for name, w in sorted(dict(config.data.mixture).items()):
        if float(w) < 0:
            raise ValueError(f"config.data.mixture.{name}: negative weight {w}")
        if float(w) > 0:
            out.append((name, float(w), os.path.join(config.data.dir, f"{name}.arrayrecord")))
    if not out:
        raise ValueError(f"config.data.mixture {dict(config.data.mixture)} enables no source")
    return out


class _EpochShuffled(grain.MapDataset):
    """Infinite index stream of one source: element i -> int64[3] (source_id, record_index, epoch).

    Epoch e is the permutation `default_rng((seed, e)).permutation(n)`. (grain's `shuffle().repeat()`
    does the same with a Feistel index shuffle, but that costs milliseconds per index for sources of a
    few hundred records; a cached numpy permutation is microseconds at any size.)
    """

    def __init__(self, length: int, seed: int, source_id: int):
        super().__init__()
        if length <= 0:
            raise ValueError(f"mixture source {source_id} is empty")
        self._n, self._seed, self._source_id = int(length), int(seed), int(source_id)
        self._perms: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return sys.maxsize

    def _perm(self, epoch: int) -> np.ndarray:
        perm = self._perms.get(epoch)
        if perm is None:  # reader threads may both compute it: same result, harmless
            perm = np.random.default_rng((self._seed, epoch)).permutation(self._n).astype(np.int64)
            for old in [e for e in list(self._perms) if e < epoch - 1]:
                self._perms.pop(old, None)
            self._perms[epoch] = perm
        return perm

    def __getitem__(self, index):
        if isinstance(index, slice):
            return self.slice(index)
        epoch, j = divmod(int(index), self._n)
        return np.asarray([self._source_id, self._perm(epoch)[j], epoch], np.int64)

    def __getstate__(self):
        return {k: (v if k != "_perms" else {}) for k, v in self.__dict__.items()}

    def __str__(self) -> str:
        return f"_EpochShuffled(n={self._n}, source_id={self._source_id})"


def mixture_index(lengths: Sequence[int], weights: Sequence[float], seeds: Sequence[int]) -> grain.MapDataset:
    """Infinite MapDataset of int64[3] (source_id, record_index, epoch) in mixture order.

    Source i is reshuffled every epoch and appears in proportion weights[i] * lengths[i]
    (`grain.MapDataset.mix` interleaves the sources deterministically in exactly these proportions).
    """
    parts = [_EpochShuffled(n, seed, i) for i, (n, seed) in enumerate(zip(lengths, seeds, strict=True))]
    if len(parts) == 1:
        return parts[0]
    return grain.MapDataset.mix(parts, weights=[w * n for w, n in zip(weights, lengths, strict=True)])


class _ToExample:
    """(source_id, record_index, epoch) -> example dict, or a reject marker (grain map; pickles to workers)."""

    def __init__(self, names: Sequence[str], paths: Sequence[str], tok: tk.Tokenizer, config, seed: int):
        self.names, self.paths = list(names), list(paths)
        self.sources = [grain.sources.ArrayRecordDataSource([p]) for p in paths]
        self.tok, self.config, self.seed = tok, config, int(seed)
        unknown = set(_source_tasks(config)) - set(dict(config.data.mixture))  # weight 0 is known, off
        if unknown:
            raise ValueError(f"config.data.source_tasks names {sorted(unknown)}, which are not mixture "
                             f"sources {sorted(dict(config.data.mixture))}")
        self.weights = [task_weights(config, n) for n in self.names]
        for n, w in zip(self.names, self.weights, strict=True):
            if not w:
                raise ValueError(f"no task enabled for mixture source {n!r} (config.data.tasks / source_tasks)")
        self.keys = [_source_key(n) for n in self.names]

    def __call__(self, item: np.ndarray) -> dict[str, Any]:
        sid, idx, epoch = (int(v) for v in item)
        where = f"{self.names[sid]}.arrayrecord[{idx}]"
        try:
            raw = self.sources[sid][idx]
        except (RuntimeError, OSError) as e:  # a chunk of the file does not read (Riegeli)
            raise rec_lib.file_error(self.paths[sid], e) from e
        reject = {"source_id": np.int32(sid), "record_index": np.int32(idx)}
        try:
            record = rec_lib.Record.from_bytes(raw)
            rng = np.random.default_rng((self.seed, self.keys[sid], epoch, idx))
            record = rec_lib.pick_variant(record, rng)  # a polished game: one of its rewrites per example
            ex = sample_example(record, self.tok, self.config, rng, self.weights[sid])
        except _Unlabeled as e:
            return {_REJECT_KEY: "unlabeled", "msg": f"{where}: {e}", **reject}
        except rec_lib.InvalidRecordError as e:
            return {_REJECT_KEY: "invalid", "msg": f"{where}: {e}", **reject}
        if ex is None:
            return {_REJECT_KEY: "no_task", "msg": f"{where}: no enabled task applies to record {record.name}",
                    **reject}
        ex["source_id"] = np.int32(sid)
        ex["record_index"] = np.int32(idx)
        return ex


class NoValidRecordError(ValueError):
    """A mixture source none of whose records gives a training example."""


# Where a process (or grain worker) reads a shard of a source, it may not see every record of it soon:
# a source is then given up on after this many draws of its size without one example. A source with one
# good record in n survives this in all but about e**-NO_VALID_DRAWS of cases.
NO_VALID_DRAWS = 32


class _Counter:
    """Drops reject markers (counting and logging them) and attaches the counts to each batch.

    Runs in the iterator's own thread (after `to_iter_dataset`), so the counts attached to a batch are
    exactly the records consumed to build it, and they survive `mp_prefetch` inside the batch.

    Until a source gives its first example, it also notes which of its records were rejected: once every
    one of them was (or NO_VALID_DRAWS times its size were drawn in vain), the source can never give a
    batch, and `keep` raises NoValidRecordError naming it and the last reason, instead of skipping forever.
    """

    def __init__(self, sources: Sequence[tuple[str, str, int]] = ()):
        self._pending = np.zeros(len(COUNTER_NAMES), np.int64)
        self._rejected = 0
        self._sources = list(sources)  # (name, path, records) per source_id
        self._unproven: dict[int, tuple[np.ndarray, list[int]]] = {
            i: (np.zeros(n, bool), [0]) for i, (_, _, n) in enumerate(self._sources)}

    def keep(self, ex: dict[str, Any]) -> bool:
        kind = ex.get(_REJECT_KEY)
        if kind is None:
            self._pending[0] += 1
            self._unproven.pop(int(ex.get("source_id", -1)), None)
            return True
        self._pending[COUNTER_NAMES.index(kind)] += 1
        self._rejected += 1
        if self._rejected <= _LOG_FIRST or self._rejected % 1000 == 0:
            log.warning("skipping %s record (%d skipped in this process): %s", kind, self._rejected, ex["msg"])
        sid = int(ex.get("source_id", -1))
        if sid in self._unproven:
            seen, draws = self._unproven[sid]
            seen[int(ex["record_index"])] = True
            draws[0] += 1
            if seen.all() or draws[0] >= NO_VALID_DRAWS * len(seen):
                name, path, n = self._sources[sid]
                how = "all" if seen.all() else f"{int(seen.sum())} read (of {draws[0]} draws)"
                raise NoValidRecordError(
                    f"mixture source {name!r} ({path}) has no valid record: {how} of its {n} records were "
                    f"skipped, the last as {kind}: {ex['msg']}. Fix or regenerate the file, or set "
                    f"data.mixture.{name}=0")
        return False

    def take(self) -> np.ndarray:
        """The counts since the last take (int64[len(COUNTER_NAMES)]), and resets them."""
        out = self._pending.copy()
        self._pending[:] = 0
        return out

    def attach(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        batch[_COUNTS_KEY] = self.take()
        return batch


# -- length buckets ------------------------------------------------------------------------------

_DEC_KEYS = ("dec_inputs", "dec_targets", "dec_mask")
_BUCKET_SALT = _source_key("length_buckets")  # decorrelates the window order from other draws


def _bucket_sizes(sizes: Sequence[int], max_len: int, what: str) -> tuple[int, ...]:
    """Sorted distinct sizes, each in [1, max_len], with max_len appended (so nothing is ever cut)."""
    sizes = [int(s) for s in sizes]
    bad = [s for s in sizes if not 0 < s <= max_len]
    if bad:
        raise ValueError(f"{what} {bad} not in [1, {max_len}]")
    return tuple(sorted(set(sizes) | {max_len}))


def _lengths(tokens: np.ndarray) -> np.ndarray:
    """Per row: 1 + the index of the last non-pad token (0 for an all-pad row)."""
    return np.where(tokens != tk.PAD_ID, np.arange(1, tokens.shape[1] + 1), 0).max(1)


class _BucketedBatchIterDataset(grain.IterDataset):
    """Windowed length bucketing, in place of `.batch(batch_size, drop_remainder=True)`.

    Pulls `window * batch_size` examples, sorts them (stable) by (decoder bucket, encoder length),
    cuts them into `window` batches and emits those in the order `default_rng((seed, salt, w))
    .permutation(window)` of window w. Each batch's `enc_tokens` is cut to the smallest of
    `enc_sizes` >= its longest row, `dec_inputs` / `dec_targets` / `dec_mask` to the smallest of
    `dec_sizes` >= its longest target; every other field is as `.batch` stacks it. The counts the
    window consumed (`counter.take()`) go to the window's first emitted batch, zeros to the others.
    """

    def __init__(self, parent: grain.IterDataset, batch_size: int, window: int, enc_sizes: tuple[int, ...],
                 dec_sizes: tuple[int, ...], seed: int, counter: _Counter,
                 shapes: tuple[tuple[int, int], ...] | None = None):
        super().__init__(parent)
        self.batch_size, self.window = int(batch_size), int(window)
        self.enc_sizes, self.dec_sizes, self.seed, self.counter = enc_sizes, dec_sizes, int(seed), counter
        self.shapes = shapes  # allowed (enc, dec) widths (`batch_shapes`); None: every pair of sizes

    def widths(self, enc_len: int, dec_len: int) -> tuple[int, int]:
        """The (encoder, decoder) widths of a batch whose longest rows are enc_len / dec_len."""
        enc_w, dec_w = prompts.bucket(enc_len, self.enc_sizes), prompts.bucket(dec_len, self.dec_sizes)
        if self.shapes is None:
            return enc_w, dec_w
        return min((s for s in self.shapes if s[0] >= enc_w and s[1] >= dec_w), key=lambda s: (s[0] + s[1], s[0]))

    def __iter__(self) -> _BucketedBatchIterator:
        return _BucketedBatchIterator(self._parent.__iter__(), self)

    def __str__(self) -> str:
        return (f"BucketedBatchIterDataset(batch_size={self.batch_size}, window={self.window}, "
                f"enc={self.enc_sizes}, dec={self.dec_sizes}, shapes={self.shapes})")


class _BucketedBatchIterator(grain.DatasetIterator):
    """State: {'parent': the parent's state at the start of the current window, 'window': its
    number, 'emitted': how many of its batches were returned}. `set_state` re-reads that window from
    the parent and skips the emitted batches (their counts were already taken), so resuming is exact;
    between windows the state is the parent's current state with emitted 0."""

    def __init__(self, parent: grain.DatasetIterator, spec: _BucketedBatchIterDataset):
        super().__init__(parent)
        self._spec = spec
        self._window = 0  # number of the next window to read
        self._start: Any = None  # parent state at the start of the current window
        self._emitted = 0
        self._batches: list[dict[str, np.ndarray]] = []  # the current window's batches not yet returned

    def _read_window(self, skip: int) -> None:
        spec = self._spec
        self._start = self._parent.get_state()
        examples = []
        for _ in range(spec.window * spec.batch_size):
            try:
                examples.append(next(self._parent))
            except StopIteration:
                break
        counts = spec.counter.take()
        n = len(examples) // spec.batch_size
        if not n:
            raise StopIteration
        cols = {k: np.stack([e[k] for e in examples[: n * spec.batch_size]]) for k in examples[0]}
        enc_len = _lengths(cols["enc_tokens"])
        dec_len = np.maximum(_lengths(cols["dec_inputs"]), _lengths(cols["dec_targets"]))
        dec_bucket = np.searchsorted(spec.dec_sizes, dec_len)
        order = np.lexsort((np.arange(len(enc_len)), enc_len, dec_bucket))  # the last key sorts first
        batches = []
        for b in range(n):
            rows = order[b * spec.batch_size:(b + 1) * spec.batch_size]
            enc_w, dec_w = spec.widths(int(enc_len[rows].max()), int(dec_len[rows].max()))
            batch = {k: v[rows] for k, v in cols.items()}  # fancy indexing: fresh contiguous arrays
            batch["enc_tokens"] = np.ascontiguousarray(batch["enc_tokens"][:, :enc_w])
            for k in _DEC_KEYS:
                batch[k] = np.ascontiguousarray(batch[k][:, :dec_w])
            batch[_COUNTS_KEY] = np.zeros_like(counts)
            batches.append(batch)
        perm = np.random.default_rng((spec.seed, _BUCKET_SALT, self._window)).permutation(n)
        batches = [batches[i] for i in perm]
        batches[0][_COUNTS_KEY] = counts
        self._batches, self._emitted = batches[skip:], min(skip, n)
        self._window += 1

    def __next__(self) -> dict[str, np.ndarray]:
        if not self._batches:
            self._read_window(0)
        self._emitted += 1
        return self._batches.pop(0)

    def get_state(self) -> dict[str, Any]:
        if self._batches:
            return {"parent": self._start, "window": self._window - 1, "emitted": self._emitted}
        return {"parent": self._parent.get_state(), "window": self._window, "emitted": 0}

    def set_state(self, state: dict[str, Any]) -> None:
        self._parent.set_state(state["parent"])
        self._window, self._batches = int(state["window"]), []
        self._spec.counter.take()  # counts read ahead before the restore belong to no batch
        if int(state["emitted"]):
            self._read_window(int(state["emitted"]))

    def __str__(self) -> str:
        return str(self._spec).replace("IterDataset", "Iterator", 1)


class TrainIterator(grain.DatasetIterator):
    """The training batches: a grain iterator that also counts skipped records (checkpointable)."""

    def __init__(self, parent: grain.DatasetIterator, sources: Sequence[tuple[str, float, int]],
                 files: Mapping[str, Mapping[str, Any]] | None = None):
        super().__init__(parent)
        self.sources = list(sources)  # (name, epochs per round, length)
        # per source name: `file_entry` ({"records", "bytes", "sample_sha256"}), saved with the state so
        # that a resume on other files (a regenerated or grown split) is refused instead of silently
        # reading other batches than the run it continues
        self.files = {name: dict(entry) for name, entry in (files or {}).items()}
        self.counters = dict.fromkeys(COUNTER_NAMES, 0)

    def __next__(self) -> dict[str, np.ndarray]:
        batch = next(self._parent)
        counts = batch.pop(_COUNTS_KEY)
        for name, c in zip(COUNTER_NAMES, counts, strict=True):
            self.counters[name] += int(c)
        return batch

    def get_state(self) -> dict[str, Any]:
        return {"pipeline": self._parent.get_state(), "counters": dict(self.counters), "files": self.files}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restores a position saved by get_state. ValueError when the state was saved on other source
        files (another record count, byte size or sampled content, `file_fingerprint`; states saved
        before the files were recorded are not checked, those saved before the fingerprint are checked
        on the size): the position indexes a shuffle of those files, so the batches would not be the ones
        the saved run went on to read."""
        then, now = state.get("files") or {}, self.files
        changed = [f"{name}: {_describe(then.get(name), now.get(name))} then, "
                   f"{_describe(now.get(name), then.get(name))} now"
                   for name in sorted(set(then) | set(now)) if _differ(then.get(name), now.get(name))]
        if then and now and changed:  # (a state saved before the files were recorded is not checked)
            raise ValueError("the training data changed since this iterator state was saved (" + "; ".join(changed)
                             + "): resuming would read other batches than the run it continues. Resume on the "
                             "files it was trained on, or start a new workdir (train.init_from= starts from "
                             "its weights)")
        self._parent.set_state(state["pipeline"])
        self.counters = {k: int(state["counters"].get(k, 0)) for k in COUNTER_NAMES}

    @property
    def examples_per_round(self) -> int:
        return int(round(sum(w * n for _, w, n in self.sources)))

    def __str__(self) -> str:
        return f"TrainIterator(sources={self.sources})"


def _differ(a: Mapping[str, Any] | None, b: Mapping[str, Any] | None) -> bool:
    """Whether two `TrainIterator.files` entries name other files; only the fields both have count (a
    state saved before the content fingerprint was recorded has records and bytes only)."""
    if a is None or b is None:
        return a is not b
    return any(a[k] != b[k] for k in set(a) & set(b))


def _describe(entry: Mapping[str, Any] | None, other: Mapping[str, Any] | None = None) -> str:
    if entry is None:
        return "absent"
    out = f"{entry['records']} records in {entry['bytes']} bytes"
    same_size = other is not None and all(entry.get(k) == other.get(k) for k in ("records", "bytes"))
    if same_size and "sample_sha256" in entry:  # the size alone would not tell them apart
        out += f" with sampled sha256 {entry['sample_sha256'][:16]}"
    return out


def file_entry(path: str, records: int) -> dict[str, Any]:
    """What a `TrainIterator` state records of one source file: its record count, size and
    `file_fingerprint`."""
    return {"records": int(records), "bytes": os.path.getsize(path), "sample_sha256": file_fingerprint(path)}


def _process(process_index: int | None, process_count: int | None) -> tuple[int, int]:
    if process_index is None or process_count is None:
        import jax  # only here: grain workers import this module and must not start JAX

        process_index = jax.process_index() if process_index is None else process_index
        process_count = jax.process_count() if process_count is None else process_count
    if not 0 <= process_index < process_count:
        raise ValueError(f"process_index {process_index} not in [0, {process_count})")
    return process_index, process_count


def length_buckets(config) -> tuple[int, tuple[int, ...], tuple[int, ...]] | None:
    """(bucket_window, encoder sizes, decoder sizes) of `config.data`, or None when bucketing is off
    (data.bucket_window 0, or both size lists empty). Each size list ends with the model's maximum
    length (added if absent); an empty list keeps that side at its maximum."""
    d = config.data
    window = int(d.get("bucket_window", 0) or 0)
    enc, dec = tuple(d.get("length_buckets", ()) or ()), tuple(d.get("dec_length_buckets", ()) or ())
    if window < 0:
        raise ValueError(f"data.bucket_window {window} < 0")
    if not window or not (enc or dec):
        return None
    _, max_enc, max_dec = _shapes(config)
    return (window, _bucket_sizes(enc, max_enc, "data.length_buckets"),
            _bucket_sizes(dec, max_dec, "data.dec_length_buckets"))


def batch_shapes(config) -> tuple[tuple[int, int], ...] | None:
    """The allowed (encoder, decoder) batch widths of `config.data.batch_shapes`, sorted, with the
    maximal pair added; None when the list is empty (every pair of the bucket sizes) or bucketing is
    off. Each pair must be two of the bucket sizes (`length_buckets`)."""
    buckets = length_buckets(config)
    listed = tuple(config.data.get("batch_shapes", ()) or ())
    if buckets is None or not listed:
        return None
    _, enc_sizes, dec_sizes = buckets
    out = set()
    for pair in listed:
        pair = tuple(pair)
        if len(pair) != 2 or pair[0] not in enc_sizes or pair[1] not in dec_sizes:
            raise ValueError(f"data.batch_shapes: {pair!r} is not an (encoder, decoder) pair of the bucket sizes "
                             f"{enc_sizes} x {dec_sizes}")
        out.add((int(pair[0]), int(pair[1])))
    return tuple(sorted(out | {(enc_sizes[-1], dec_sizes[-1])}))


def make_train_iterator(config, tokenizer: tk.Tokenizer, *, process_index: int | None = None,
                        process_count: int | None = None) -> TrainIterator:
    """Infinite iterator of this process's training batches (leading dim batch_size // process_count).

    Deterministic given config.data.shuffle_seed; `config.data.num_workers` grain worker processes
    (0 = in-process, with `config.data.get('read_threads', 2)` reader threads).

    With length buckets on (`length_buckets(config)`: data.bucket_window > 0 and data.length_buckets /
    data.dec_length_buckets) the batches' text widths vary (see "Length buckets" in the module
    docstring); that needs process_count == 1 for now (ValueError otherwise), since every process
    would bucket its own shard and the per-process shapes of one global batch could differ.
    """
    process_index, process_count = _process(process_index, process_count)
    global_batch = int(config.data.batch_size)
    if global_batch % process_count:
        raise ValueError(f"data.batch_size {global_batch} is not divisible by {process_count} processes")
    batch = global_batch // process_count
    sources = mixture_sources(config)
    names = [n for n, _, _ in sources]
    paths = [p for _, _, p in sources]
    lengths = []
    for path in paths:
        reader = rec_lib.RecordReader(path)  # clear error for a missing or half-written file
        lengths.append(len(reader))
        reader.close()
        if not lengths[-1]:
            raise ValueError(f"mixture source {path} holds no records")
    seed = int(config.data.shuffle_seed)
    index = mixture_index(lengths, [w for _, w, _ in sources],
                          [seed * 1_000_003 + _source_key(n) for n in names])
    ds = index[process_index::process_count].map(_ToExample(names, paths, tokenizer, config, seed))
    threads = int(config.data.get("read_threads", 2))
    counter = _Counter(list(zip(names, paths, lengths, strict=True)))
    it = (ds.to_iter_dataset(grain.ReadOptions(num_threads=threads, prefetch_buffer_size=max(16, 2 * batch)))
          .filter(counter.keep))
    buckets = length_buckets(config)
    if buckets is None:
        it = it.batch(batch, drop_remainder=True).map(counter.attach)
    else:
        if process_count > 1:
            raise ValueError("data.length_buckets needs process_count == 1 for now (each process would "
                             f"bucket its own shard, so batch shapes would differ across the {process_count} "
                             "processes); set data.bucket_window=0")
        window, enc_sizes, dec_sizes = buckets
        it = _BucketedBatchIterDataset(it, batch, window, enc_sizes, dec_sizes, seed, counter, batch_shapes(config))
    workers = int(config.data.num_workers)
    if workers > 0:
        # Bucketing reads a whole window before its first batch (each worker buckets its own slice):
        # buffer a window so that the read overlaps the training steps on the previous one.
        per_worker = 2 if buckets is None else max(2, buckets[0])
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=workers, per_worker_buffer_size=per_worker))
    train_it = TrainIterator(iter(it), [(n, w, ln) for (n, w, _), ln in zip(sources, lengths, strict=True)],
                             {n: file_entry(p, ln) for n, p, ln in zip(names, paths, lengths, strict=True)})
    log.info("mixture: %s (weights are epochs per round: a bigger file takes a bigger share)", ", ".join(
        f"{name} {n} records x {w:g} = {100 * w * n / train_it.examples_per_round:.1f}% of examples"
        for name, w, n in train_it.sources))
    return train_it


# -- evaluation ----------------------------------------------------------------------------------


def _stack(examples: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.stack([e[k] for e in examples]) for k in examples[0]}


def make_eval_batches(config, tokenizer: tk.Tokenizer, split: str, tasks: Sequence[Task | str] = (Task.GUESSER,),
                      max_examples: int | None = None, *, batch_size: int | None = None,
                      process_index: int = 0, process_count: int = 1) -> list[dict[str, np.ndarray]]:
    """Deterministic eval batches of `data.dir/<split>.arrayrecord`, in file order, no shuffling.

    Each valid labeled record gives one example per task in `tasks` that applies to it (stop: 'yes'
    and 'no'; the turn of questioner / oracle_answer / stop-'no' is drawn from (shuffle_seed, split,
    record index)), up to `max_examples`. The last batch is padded with copies of the first example
    marked `valid=False`. `batch_size` defaults to data.batch_size (global); with several processes
    each takes its contiguous batch_size / process_count rows of every global batch.
    """
    tasks = [Task(t) for t in tasks]
    batch_size = int(batch_size or config.data.batch_size)
    if batch_size % process_count:
        raise ValueError(f"eval batch_size {batch_size} is not divisible by {process_count} processes")
    path = os.path.join(config.data.dir, f"{split}.arrayrecord")
    reader = rec_lib.RecordReader(path)
    seed, key = int(config.data.shuffle_seed), _source_key(split)
    examples: list[dict[str, np.ndarray]] = []
    skipped = 0
    try:
        for i in range(len(reader)):
            if max_examples is not None and len(examples) >= max_examples:
                break
            try:
                exs = _expand(reader[i], tokenizer, config, np.random.default_rng((seed, key, 0, i)), tasks)
            except rec_lib.InvalidRecordError as e:
                skipped += 1
                log.warning("eval %s: skipping record %d: %s", split, i, e)
                continue
            for ex in exs:
                ex["source_id"], ex["record_index"] = np.int32(0), np.int32(i)
            examples += exs
    finally:
        reader.close()
    if max_examples is not None:
        examples = examples[:max_examples]
    if skipped:
        log.warning("eval %s: skipped %d invalid or unlabeled records of %d", split, skipped, len(reader))
    if not examples:
        raise ValueError(f"{path}: no eval examples for tasks {[t.value for t in tasks]}")
    n_batches = -(-len(examples) // batch_size)
    pad = dict(examples[0], valid=np.bool_(False))
    examples += [pad] * (n_batches * batch_size - len(examples))
    local = batch_size // process_count
    return [_stack(examples[b * batch_size + process_index * local: b * batch_size + (process_index + 1) * local])
            for b in range(n_batches)]
