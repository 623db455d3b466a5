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
questioner / oracle_answer / stop-'no' examples; unlabeled records (target -1: captioning or detection
data, a self-play pool) give only the tasks that need no target, caption (given a caption) and detection
(given labeled boxes; so a pool with labels trains detection where it is enabled), with target_box zeros,
and are skipped as unlabeled where none of those is enabled (`_examples`).

Task weights (`config.data.tasks`, {task: weight}) are RELATIVE SAMPLING WEIGHTS: every visit of a
record in training yields ONE example whose task is drawn with probability proportional to its
weight among the tasks that record supports (stop then picks 'yes' / 'no' with equal odds when the
record has turns). One example per record visit keeps the pipeline 1:1 (random access, exact
mixture proportions, cheap checkpoints) and never puts several examples of one image in a batch.
Weight 0 disables a task. `expand_record` instead returns every enabled task's example at once
(stop: both 'yes' and 'no'); evaluation uses that form.

All randomness of an example (task, turn k) is drawn from `np.random.default_rng((seed,
crc32(source), epoch, record_index))`, so it is the same whatever the worker count or host.

Mixture (`config.data.mixture`, {record file stem in data.dir, or a `tfds:NAME[/CONFIG]:SPLIT` key
naming a prepared TFDS split in data.tfds_data_dir (`_sources`): weight}): weights are EPOCHS PER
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
  target_box    float32 [B, 4]        target box, pixel xyxy of the ORIGINAL image (zeros
                                      where the record has no target)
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

Layout (MaxText's input_pipeline/): this file is the one public face; the parts live in private modules,
one concern each: `_tasks` (tasks and weights), `_examples` (examples per task), `_regions` (the
grounding heads' targets), `_sources` (record files and TFDS splits behind one reading interface, file
entries), `_mixture` (mixture index, epoch shuffling, `_ToExample`, counters), `_buckets` (length buckets,
batch shapes), `_state` (`TrainIterator`), `_train` (`make_train_iterator`), `_eval` (`make_eval_batches`).
"""

import grain  # noqa: F401 (re-exported: tests reach grain's checkpoint handlers through it)

from sinvig_jax.constants import RELATION_RANKS
from sinvig_jax.images import preprocess_image  # its old home
from sinvig_jax.input_pipeline._buckets import _lengths, batch_shapes, length_buckets
from sinvig_jax.input_pipeline._eval import make_eval_batches
from sinvig_jax.input_pipeline._examples import (
    expand_record,
    sample_example,
)
from sinvig_jax.input_pipeline._mixture import (
    COUNTER_NAMES,
    NO_VALID_DRAWS,
    NoValidRecordError,
    _ToExample,
    mixture_index,
    mixture_sources,
)
from sinvig_jax.input_pipeline._regions import (
    CANDIDATE_TASKS,
    POINTER_TASKS,
    REGION_KEYS,
    REGION_WORDS,
    RELATION_KEYS,
    candidate_cells,
    cell_objects,
    dialogue_candidates,
    image_grid,
    object_descriptions,
    region_targets,
    relation_targets,
)
from sinvig_jax.input_pipeline._sources import file_entry
from sinvig_jax.input_pipeline._state import TrainIterator
from sinvig_jax.input_pipeline._tasks import TASK_IDS, TASKS, task_weights, trained_tasks
from sinvig_jax.input_pipeline._train import make_train_iterator

__all__ = [
    "CANDIDATE_TASKS", "COUNTER_NAMES", "NO_VALID_DRAWS", "POINTER_TASKS", "REGION_KEYS", "REGION_WORDS",
    "RELATION_KEYS", "RELATION_RANKS", "TASKS", "TASK_IDS", "NoValidRecordError", "TrainIterator", "_ToExample",
    "_lengths", "batch_shapes", "candidate_cells", "cell_objects", "dialogue_candidates", "expand_record",
    "file_entry", "image_grid", "length_buckets", "make_eval_batches",
    "make_train_iterator", "mixture_index", "mixture_sources", "object_descriptions",
    "preprocess_image", "region_targets", "relation_targets", "sample_example", "task_weights", "trained_tasks",
]
