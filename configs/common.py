"""Fields every config shares; each config file fills in its own values."""

import ml_collections


def base_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.model = ml_collections.ConfigDict()

    c.tokenizer = ml_collections.ConfigDict()
    c.tokenizer.path = ""
    c.tokenizer.vocab_size = 2048  # total ids incl. 4 specials + 1000 bins; must be <= model.vocab_size

    c.data = ml_collections.ConfigDict()
    c.data.dir = ""
    c.data.tfds_data_dir = ""  # where `tfds:NAME[/CONFIG]:SPLIT` mixture keys are prepared ("" = TFDS's default)
    # {record file stem in data.dir: epochs per round}; weight 0 disables a source.
    c.data.mixture = {}
    c.data.val = ""
    # Task examples made from each dialogue record (relative weights; 0 disables a task).
    c.data.tasks = {"questioner": 1.0, "guesser": 1.0, "oracle_answer": 1.0, "oracle_request": 0.5,
                    "caption": 0.25, "stop": 1.0}
    # {mixture source: {task: weight}} overriding data.tasks for that source (e.g. grounding-only sets).
    c.data.source_tasks = {}
    c.data.batch_size = 32  # global batch
    c.data.num_workers = 0  # grain worker processes (0 = in-process)
    c.data.shuffle_seed = 0
    # Length-bucketed training batches (input_pipeline "Length buckets"): windows of bucket_window
    # batches sorted by text length, each batch's text cut to the smallest bucket >= its longest row.
    # bucket_window 0 (or no buckets) = off: every batch padded to model.max_enc_text_len / max_dec_len.
    c.data.length_buckets = ()  # encoder text sizes; the model maximum is always added
    c.data.dec_length_buckets = ()  # decoder sizes; likewise
    c.data.bucket_window = 0
    # (enc, dec) pairs of those sizes allowed as batch shapes (plus the maximal one); () = every pair
    c.data.batch_shapes = ()

    c.optim = ml_collections.ConfigDict()
    c.optim.name = "adamw"
    c.optim.lr = 1e-3
    c.optim.b1 = 0.9
    c.optim.b2 = 0.999
    c.optim.eps = 1e-8
    c.optim.weight_decay = 0.01
    c.optim.clip_norm = 1.0
    c.optim.schedule = "cosine"  # cosine | polynomial | constant
    c.optim.warmup_frac = 0.06
    c.optim.end_lr_frac = 0.0
    # optim.name='muon' only (optim.py): Muon's peak rate and momentum on the hidden matrices (no weight decay)
    c.optim.muon_lr = 0.02
    c.optim.muon_beta = 0.95
    c.optim.muon_ns_steps = 5  # Newton-Schulz iterations per update (optax's default)

    c.train = ml_collections.ConfigDict()
    c.train.total_steps = 1000
    # > 0: train() may take this many wall seconds, evals and checkpoints included. At each log step it
    # sets the run's length from the measured pace (at most total_steps, as a steady schedule decays
    # to its end there; train_budget.budget_total_steps); a resumed run keeps its checkpoint's length.
    c.train.time_budget_s = 0.0
    c.train.label_smoothing = 0.1
    # The loss weights below (region, candidate, relation) are inputs of the compiled step
    # (losses.loss_hparams), so a sweep over them reuses the persistent cache's programs.
    c.train.region_loss_weight = 1.0  # with model.region_heads: weight of the region word, box and pointer losses
    # with model.region_heads: word and box logits on the first K object-holding cells only (0 = all cells;
    # exact when K covers every image's objects, else train/region_cells_dropped says what is left out)
    c.train.region_cells = 0
    c.train.candidate_loss_weight = 1.0  # with model.candidate_head: weight of the candidate-cell loss
    c.train.relation_loss_weight = 1.0  # with model.relation_head: weight of the rank + near losses
    c.train.bin_label_sigma = 0.0  # >0: Gaussian soft targets over neighbouring location bins (train.py)
    c.train.log_every = 50
    c.train.eval_every = 500
    c.train.eval_batches = 8
    c.train.ckpt_every = 500
    # JAX's persistent compilation cache (a directory; "" = off): resumed runs and later rounds with the
    # same shapes skip recompiling (train.enable_compile_cache)
    c.train.compile_cache = ""
    c.train.keep_ckpts = 3
    c.train.best_metric = "val/guesser_success"
    c.train.init_from = ""  # a checkpoint (workdir or step dir) whose params start a fresh run (train.warm_start)

    c.mesh = ml_collections.ConfigDict()
    c.mesh.data = -1  # -1: all remaining devices
    c.mesh.fsdp = 1

    c.decode = ml_collections.ConfigDict()
    c.decode.beam_size = 1
    c.decode.max_question_len = 24
    c.decode.stop_threshold = 0.5
    c.decode.max_turns = 5
    return c
