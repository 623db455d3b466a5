"""The dense grounding heads' targets per image-grid cell: which object each cell holds, its words
and box (`region_targets`), the candidates left after k answers (`candidate_cells`), and the
relations of each object to the others (`relation_targets`)."""

from __future__ import annotations

import numpy as np

from data_pipelines import records as rec_lib
from sinvig_jax import tokenizer as tk
from sinvig_jax.constants import RELATION_RANKS
from sinvig_jax.input_pipeline._tasks import TASKS
from sinvig_jax.prompts import Task

REGION_WORDS = 4  # word pieces kept per object in the region targets
REGION_KEYS = ("region_words", "region_bins", "target_cell", "region_cands")  # batch fields with model.region_heads
RELATION_KEYS = ("region_rank", "region_near")  # and with model.relation_head (`relation_targets`)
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
      target_cell   int32 []                      the cell of the target's box centre (-1: no target)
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
    target = _cell(record.target_box, record, grid) if record.target >= 0 else -1
    return {"region_words": words, "region_bins": bins, "target_cell": np.int32(target),
            "region_cands": np.full(n, -1, np.int32)}


def relation_targets(record: rec_lib.Record, tok: tk.Tokenizer, owner: np.ndarray,
                     max_words: int = REGION_WORDS) -> dict[str, np.ndarray]:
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

    The landmarks' label pieces fill max_words in the order of the landmarks' indices.
    """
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
    pieces = {x: tok.encode(x) if x else [] for x in set(labels)}
    held = np.flatnonzero(owner >= 0)
    rank[held] = obj_rank[owner[held]]
    for cell in held:
        ids = list(dict.fromkeys(t for j in nearest_to[owner[cell]] for t in pieces[labels[j]]))[:max_words]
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
            regions.update(relation_targets(record, tok, owner))
        for ex in examples:
            ex.update(regions)
            task = TASKS[int(ex["task_id"])]
            if task not in POINTER_TASKS:
                ex["target_cell"] = np.int32(-1)
            if task in CANDIDATE_TASKS:
                ex["region_cands"] = candidate_cells(record, owner, int(ex["turn"]))
    return examples
