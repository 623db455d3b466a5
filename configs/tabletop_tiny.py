"""Tiny SInViG model on the procedurally generated tabletop world, sized for 2 CPU cores.

Generate the world and tokenizer, then train round 0:

  python -m data_pipelines.tabletop --out data/tabletop
  python -m sinvig_jax.tokenizer --corpus data/tabletop/corpus.txt --out data/tabletop/tokenizer.model --vocab_size 1536
  python -m sinvig_jax.train --config configs/tabletop_tiny.py --workdir workdirs/tabletop_r0

Or all of it (world, tokenizer, R0, test evaluation): `bash launch/tabletop_r0.sh`.
Override any field, e.g. `--config.train.total_steps=200 --config.data.mixture.train=0.5`.
What each choice measured: docs/EXPERIMENTS.md; current results: BENCHMARKS.md.
"""

import ml_collections

from configs import common
from sinvig_jax.models.sizes import get_model_config


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = common.base_config()
    c.model = get_model_config("tabletop_tiny")
    # Location tokens trained from scratch (OFA starts from pretrained ones): their embeddings start
    # smooth across neighbouring bins, and the box targets are Gaussian over bins (train.bin_label_sigma).
    c.model.smooth_bin_init = True
    c.model.image_pos = "bins"  # image grid positions start as the location tokens of the cell centres
    # Training-only dense grounding heads on the image tokens: each cell's object words and box, and a
    # pointer to the target's cell for prompts that single it out (docs/DESIGN.md).
    c.model.region_heads = True
    # Per cell: is its object still a candidate after the prompt's dialogue prefix (targets from the
    # world's meta: candidates0, dialogue[i].after).
    c.model.candidate_head = True
    # The word and box heads on the first 8 object-holding cells only (at most 7 here: the same losses).
    c.train.region_cells = 8
    c.model.image_size = 96  # the world's native size: a 6x6 grid of image tokens
    # Plain pre-LN blocks: no dropout, no NormFormer extras, an FFN of 2x d_model.
    c.model.dropout = 0.0
    c.model.normformer = False
    c.model.ffn_dim = 256
    c.model.resnet_stem = "patch"  # one 4x4/4 conv instead of the 7x7/2 conv and 3x3/2 max pool
    c.model.qk_norm = True  # RMSNorm on each head's queries and keys
    c.model.ffn_activation = "relu2"  # squared ReLU in the FFNs
    c.model.zero_init_out = True  # attention output and FFN second matrices start at zero
    # Per cell: its object's rank among its label's objects from the left / right, and the labels it is
    # the nearest of its label to (targets from boxes and labels); its losses at weight 3.
    c.model.relation_head = True
    c.train.relation_loss_weight = 3.0
    # Each utterance's tokens also get a projection (zero at init) of the mean embedding of the utterance
    # after it, so a question's tokens carry its answer.
    c.model.reply_embed = True

    c.tokenizer.path = "data/tabletop/tokenizer.model"
    c.tokenizer.vocab_size = 1536

    c.data.dir = "data/tabletop"
    # R0 data: the dialogues, the world's referring set (its RefCOCO, 20% of it ordinal / relational
    # requests; grounding tasks only) and the counterfactual twins of the train dialogues (the same
    # scene and question, the other answer, another target), one epoch each per round.
    c.data.mixture = {"train": 1.0, "refer": 1.0, "twins": 1.0}
    c.data.source_tasks = {"refer": {"guesser": 1.0, "detection": 1.0},
                           "twins": {"guesser": 2.0, "questioner": 1.0, "oracle_answer": 1.0, "stop": 1.0}}
    c.data.val = "val"
    c.data.batch_size = 32
    c.data.num_workers = 1  # decode/tokenise in a grain worker, off the trainer's process
    c.data.tasks.guesser = 2.0  # grounding is the slowest skill to learn from scratch
    c.data.tasks.detection = 1.0  # every object's box: dense grounding supervision (OFA pre-training task)
    # Length-bucketed batches: windows of 16 batches sorted by length, each cut to its bucket (one compile
    # per batch shape); --config.data.bucket_window=0 turns it off.
    c.data.length_buckets = (16, 32, 48, 64)
    c.data.dec_length_buckets = (8,)
    c.data.bucket_window = 16
    # The (enc, dec) shapes allowed: the rare pairs pad into these, 6 shapes to compile instead of 9.
    c.data.batch_shapes = ((16, 32), (32, 8), (48, 8), (64, 8), (64, 32))

    c.optim.lr = 2e-3  # AdamW's peak rate (embeddings, heads, norms, biases)
    c.optim.schedule = "cosine"
    c.optim.warmup_frac = 0.015  # of train.total_steps (a time budget keeps the cap's warmup)
    # Muon on the hidden matrices (optim.muon_dimension_numbers: attention, FFN, image projection and
    # ResNet convolutions) at its own peak rate; AdamW at optim.lr on the rest.
    # --config.optim.name=adamw switches it off.
    c.optim.name = "muon"
    c.optim.muon_lr = 0.02

    # A fixed number of steps, so the same seed gives the same weights on any machine. A wall-clock budget
    # is an explicit option: --config.train.time_budget_s=1150 runs as many steps as fit in it at the
    # measured pace, at most total_steps (set it higher, e.g. 4800, for a fast machine).
    c.train.total_steps = 3000
    c.train.time_budget_s = 0.0
    c.train.log_every = 25
    c.train.eval_every = 550
    c.train.eval_batches = 10  # the whole val split (300 dialogues; the last batch padded)
    c.train.ckpt_every = 550
    # Compiled programs persist here: a resumed run, later rounds and sweep arms load them
    c.train.compile_cache = "~/.cache/sinvig_jax/xla"
    c.train.label_smoothing = 0.0
    c.train.bin_label_sigma = 10.0

    c.mesh.data = -1
    c.mesh.fsdp = 1

    if arg == "smoke":  # a few steps, for tests and quick checks
        c.train.total_steps = 4
        c.train.time_budget_s = 0.0
        c.train.log_every = 1
        c.train.eval_every = 0
        c.train.ckpt_every = 2
        c.data.batch_size = 8
        c.data.num_workers = 0
        c.data.bucket_window = 0  # one batch shape: one compile
        c.data.batch_shapes = ()  # (those of the full config's buckets)
        c.train.compile_cache = ""  # tests and quick checks leave no cache behind
    return c
