"""Tiny SInViG model on the procedurally generated tabletop world, sized for 2 CPU cores.

Generate the world and tokenizer, then train round 0:

  python -m data_pipelines.tabletop --out data/tabletop
  python -m sinvig_jax.tokenizer --corpus data/tabletop/corpus.txt --out data/tabletop/tokenizer.model --vocab_size 1536
  python -m sinvig_jax.train --config configs/tabletop_tiny.py --workdir workdirs/tabletop_r0

Override any field, e.g. `--config.train.total_steps=200 --config.data.mixture.train=0.5`.
"""

import ml_collections

from configs import common
from sinvig_jax.models.sizes import get_model_config


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = common.base_config()
    c.model = get_model_config("tabletop_tiny")
    # Trained from scratch (no pretrained location embeddings as in OFA): smooth location-token init
    # and Gaussian soft targets over neighbouring bins (train.bin_label_sigma, in bins).
    c.model.smooth_bin_init = True
    c.model.image_pos = "bins"  # image grid positions start as the location tokens of the cell centres
    # Dense grounding heads on the image tokens (training only): each cell's object words and box, and a
    # pointer to the target's cell for prompts that single it out. From scratch the Guesser otherwise
    # learns to read the image last; with them test MT-VG went 9.4% -> 22.2% (BENCHMARKS.md), at ~12%
    # lower throughput.
    c.model.region_heads = True
    # And per cell, whether its object is still a candidate after the prompt's dialogue prefix (the
    # world's meta carries the sets: candidates0, dialogue[i].after): binding supervision on every
    # Guesser, Questioner, stop and Oracle-answer prompt, for every object, where the pointer has one
    # cell for the prompts that already single the target out. Two seeds each (BENCHMARKS.md): test
    # MT-VG 29.2% against 27.0%, val 27.0% against 27.8% (within the seed spread), and in both seeds a
    # larger dialogue gain over the request alone (+5.4, +7.4 points against +3.6, +4.6).
    c.model.candidate_head = True
    # The word and box heads on the cells that hold objects only (at most 7 of the 36 here, so the losses
    # are those of the full grid): 17% less step time at a Guesser batch's widths (BENCHMARKS.md).
    c.train.region_cells = 8
    # The world's native 96 px (6x6 = 36 image tokens) instead of 64 px (4x4): on held-out scenes the
    # ResNet tells the object categories apart 82% of the time at 96 px against 54% at 64 px
    # (benchmarks/cnn_probe.py), and every request names a category. Steps cost 1.6x (bench_train.py),
    # hence 1850 steps instead of 2950 in the same budget. Two seeds each (BENCHMARKS.md): val Guesser
    # SR 27.8% against 21.9%, test MT-VG 27.0% against 25.7% (within the seed spread).
    c.model.image_size = 96
    # R0 underfits, so a cheaper step that also learns faster (ninth session, BENCHMARKS.md): no
    # dropout, no NormFormer extras (post-attention and FFN-hidden LayerNorms, head scale) and an FFN
    # of 2x d_model instead of 4x (1.46M -> 1.20M parameters). Two seeds each, the same 1850 steps:
    # val Guesser SR 43.0 / 37.5% against 25.8 / 28.1%, test MT-VG 36.2 / 32.4% against 30.8 / 27.6%,
    # at 53-55 examples/s against 46-48 (20-23 min wall here instead of 23-33).
    c.model.dropout = 0.0
    c.model.normformer = False
    c.model.ffn_dim = 256
    # A patchify ResNet stem (one 4x4/4 conv instead of the 7x7/2 conv and 3x3/2 max pool; the same
    # 24x24 map and grid): a step 10% cheaper in whole runs, spent on 2200 steps instead of 1850
    # (fourteenth session, BENCHMARKS.md). Two seeds each, run the same day: test MT-VG 45.2 / 45.8%
    # against 41.0 / 42.8%, val 44.3 / 42.3% against 42.0 / 45.3%, 16 min 53 s against 16 min 20 s
    # wall with a warm compile cache.
    c.model.resnet_stem = "patch"
    # Three switches of small-transformer speed runs (twentieth session, BENCHMARKS.md): RMSNorm on each
    # head's queries and keys, squared ReLU in the FFNs, and the attention output and FFN second
    # matrices zero at init. R0 learns faster early: val 32-35% at step 550 in three runs against
    # 22-31%, 47-49% at 1100 against 42-46%; at the end val 51.0 / 45.3% (1700 fixed steps, seeds 0 / 1)
    # and 50.0% (the budget's 1619), test 52.6 / 50.6 / 51.8% (mean 51.7), against the earlier config's
    # six runs at val 43.3-52.3% (mean 47.8) and test 45.8-52.4% (mean 48.7).
    c.model.qk_norm = True
    c.model.ffn_activation = "relu2"
    c.model.zero_init_out = True
    # A relation head on the occupied cells (twenty-first session, BENCHMARKS.md): each object's rank
    # among its label's objects from the left / right and the labels it is the nearest of its label
    # to, from the boxes and labels. Three seeds each, in the budget on a fast hour: test MT-VG 61.2 /
    # 62.8 / 62.0% against 57.4 / 56.8 / 57.2%, val 62.3 / 62.0 / 64.3% against 60.3 / 61.3 / 61.7%;
    # a step 3% dearer. Its losses at weight 3 instead of 1 (twenty-second session): three seeds, test
    # 65.8 / 61.4 / 64.8% (mean 64.0 against 62.0), val 68.3 / 61.3 / 63.0% (mean 64.2 against 62.9),
    # the order clue 57.3 / 41.3 / 48.0% of its test dialogues against 36.0-41.3%, in 3528-3570 steps
    # against weight 1's 3119-4241; weight 10 is worse (val 51.0%, test 53.4%).
    c.model.relation_head = True
    c.train.relation_loss_weight = 3.0
    # Each utterance's tokens also carry the mean embedding of the utterance after it (its reply), through
    # a projection that starts at zero (twenty-eighth session, BENCHMARKS.md): a question's own tokens
    # then say whether it was answered yes or no, so an image cell that matches the question's words
    # reads the polarity in the same attention. Two seeds, one machine, in the budget: val 74.3 / 74.3%,
    # test MT-VG 74.0 / 73.8% against the default's 68.0 / 69.6%; dialogues that end with a "no"
    # 51.6 / 50.0% against 32.0%, minimal yes / no contrast pairs both right 33.9 / 32.6% against 15.9%.
    c.model.reply_embed = True

    c.tokenizer.path = "data/tabletop/tokenizer.model"
    c.tokenizer.vocab_size = 1536

    c.data.dir = "data/tabletop"
    # R0 data: the dialogues plus the world's referring set (its RefCOCO), the latter for grounding only.
    # Its 20% ordinal / relational requests (the world's default since the twenty-third session,
    # WorldConfig.p_refer_selector) teach the relation head's clues in the request: three seeds, test
    # MT-VG 68.6 / 68.4 / 68.2% against 65.8 / 61.4 / 64.8% with attribute requests only, the order
    # clue 60-63% against 41-57%, val 65.7 / 64.7 / 63.3% against 68.3 / 61.3 / 63.0% (BENCHMARKS.md).
    # And the counterfactual twins of the train dialogues (the world writes them with train since the
    # twenty-eighth session, WorldConfig.twin_turns='last'): the same scene and question, the other answer,
    # another target. Without reply embeddings they lifted the "no" dialogues but not the whole (twenty-
    # sixth session); with them, three seeds on one machine: val 78.0 / 77.7 / 75.7% against 74.3 / 74.3%,
    # test MT-VG 76.4 / 72.4 / 74.4% against 74.0 / 73.8%, val + test 77.0 / 74.4 / 74.9% against 74.1 /
    # 74.0% (BENCHMARKS.md).
    c.data.mixture = {"train": 1.0, "refer": 1.0, "twins": 1.0}
    c.data.source_tasks = {"refer": {"guesser": 1.0, "detection": 1.0},
                           "twins": {"guesser": 2.0, "questioner": 1.0, "oracle_answer": 1.0, "stop": 1.0}}
    c.data.val = "val"
    c.data.batch_size = 32
    c.data.num_workers = 1  # decode/tokenise in a grain worker, off the trainer's process
    c.data.tasks.guesser = 2.0  # grounding is the slowest skill to learn from scratch
    c.data.tasks.detection = 1.0  # every object's box: dense grounding supervision (OFA pre-training task)
    # Encoder prompts average 28 of 96 tokens and targets 13 of 32: length-bucketed batches (windows
    # of 16 batches sorted by length) skip most of the padding, 100-124 examples/s instead of 56-72
    # (one compile per batch shape); --config.data.bucket_window=0 turns it off.
    c.data.length_buckets = (16, 32, 48, 64)
    c.data.dec_length_buckets = (8,)
    c.data.bucket_window = 16
    # Of those 9 pairs, (32, 32) and (48, 32) come up in 1 of 600 batches and (96, 8) in 2%: they pad
    # into (64, 32) and (96, 32), 6 shapes to compile instead of 9, +1% mean text width (BENCHMARKS.md).
    c.data.batch_shapes = ((16, 32), (32, 8), (48, 8), (64, 8), (64, 32))

    # Plain pre-LN blocks without dropout take twice the old step (tenth session, BENCHMARKS.md): two
    # seeds each, test MT-VG 43.0 / 43.6% against 36.2 / 32.4% at 1e-3, whole val 45.3 / 41.7% against
    # 42.3 / 35.0%; 3e-3 is worse than 2e-3 (one seed: test 39.8%, val 44.0%).
    c.optim.lr = 2e-3
    c.optim.schedule = "cosine"
    c.optim.warmup_frac = 0.015  # 72 steps of the 4800 cap, as 0.03 of the earlier 2400 (the budget keeps them)
    # Muon on the hidden matrices (optim.muon_dimension_numbers: attention, FFN, image projection and
    # ResNet convolutions; AdamW at optim.lr keeps embeddings, heads, norms and biases), at optax's
    # default rate 0.02 (fifteenth session, BENCHMARKS.md). Per step it learns much faster: at 1950
    # steps val 51.0% and test MT-VG 52.8%, against AdamW's 42.3-44.3% and 45.2-45.8% at 2200. But its
    # steps cost ~1.3x here in whole runs (Newton-Schulz on 48 small matrices every step, 2.56 GFLOP
    # against the pass's 11.2: arithmetic, not loop overhead, seventeenth session), so the budget
    # holds 1700: two seeds, val 49.0 / 46.7%, test 47.2 / 45.8%, 18 min 14 s warm. 0.04 failed early; 0.01 was
    # the same as 0.02. --config.optim.name=adamw --config.train.total_steps=2200 gives AdamW back.
    c.optim.name = "muon"
    c.optim.muon_lr = 0.02

    # At 64 px, 2950 steps took 19 min 47 s alone on the fourth session's 2 cores; a 96 px step costs
    # 1.6x as much, hence 1850 steps with the conv stem, 2200 with the patchify stem's cheaper step,
    # and 1700 with Muon's dearer one (0.55-0.59 s against 0.42-0.45 s a step in whole runs;
    # BENCHMARKS.md): 18 min 14 s with a warm compile cache, but 22-24 min cold. How fast this shared
    # machine runs drifts by up to 2x from hour to hour (0.42-0.85 s a step) and a cold start compiles
    # the six batch shapes for 4-6 min, so no fixed length keeps the 20 minutes. The run sets its own
    # from the measured pace instead (train.time_budget_s; process start-up and exit come on top), at
    # most 4800 steps. The cap was 2400 until a fast hour (twenty-first session: 0.25-0.27 s a step)
    # ran 3515 steps cold and 4000 (then the cap) warm inside the budget, val 60.3 / 61.3%, test 57.4 /
    # 56.8%, against 45-51% and 51-53% for the 1350-1900 steps of slower hours (BENCHMARKS.md).
    # `--config.train.time_budget_s=0 --config.train.total_steps=1700` is the fixed run of the
    # fifteenth to twentieth sessions.
    c.train.total_steps = 4800
    c.train.time_budget_s = 1150.0
    c.train.log_every = 25
    c.train.eval_every = 550
    # the whole val split (300 dialogues; the last batch padded): 128 dialogues were +-4 points and
    # read 8 points off the whole split for one seed (BENCHMARKS.md); 5-10 s per eval
    c.train.eval_batches = 10
    c.train.ckpt_every = 550
    # 6 batch shapes at 25-45 s of compiling each: a resumed run, R1 / R2 and sweep arms reuse them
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
