"""Self-evolution on the tabletop world: R0 -> R1 -> R2 of the tiny model, on 2 CPU cores.

  python -m sinvig_jax.evolve --config configs/evolve_tabletop.py --workdir workdirs/evolve
  python -m sinvig_jax.evolve --config configs/evolve_tabletop.py --workdir workdirs/evolve \\
      --config.r0_checkpoint=workdirs/tabletop_r0            # start from a trained R0
  python -m sinvig_jax.evolve --config configs/evolve_tabletop.py:smoke --workdir /tmp/evolve_smoke   # minutes

Ablations are overrides (launch/evolve_ablations.sh): `--config.polish.enabled=False` (raw self-play
dialogues), `--config.data_mode=HO` (dialogue data only, no referring / detection / caption data),
`--config.round.generated=False` (the steps-only control: the rounds' training without their data),
`--config.selfplay.answers_fit=True` (drop games whose answers miss their questions' alternatives),
`--config.selfplay.oracle_user=True` (an upper bound: the world's truthful user plays the Oracle in self-play),
`--config.selfplay.dialogue_needed=True` (keep only the games that the request alone would not have won).
"""

import ml_collections

from configs import tabletop_tiny


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.rounds = 2  # R1..R<rounds> after R0
    c.world = "data/tabletop"  # the tabletop world (written with its tokenizer when missing)
    c.world_size = "default"  # default | small: the world's generator settings when it is written
    c.r0_checkpoint = ""  # a trained R0 workdir; "" trains R0 with `train` into WORKDIR/r0/train
    c.train = tabletop_tiny.get_config()  # R0's training config; every round starts from it
    c.data_mode = "HE"  # HE: the world's dialogue + referring / detection / caption data; HO: dialogues only
    c.dialogue_sources = ("train", "twins")  # the mixture sources that are dialogue data (HO keeps these)

    c.round = ml_collections.ConfigDict()
    c.round.epochs_generated = 1.0  # this round's self-play data, epochs per round (the paper: 1)
    c.round.epochs_other = 0.1  # every other source, earlier rounds' self-play data included (the paper: 0.1)
    c.round.steps = 0  # > 0: this many steps per round instead of the epochs' count
    c.round.min_steps = 200  # at least this many steps per round
    # False: a control arm, each round trains the same way on the other sources only (no self-play, no
    # polishing): what a round's steps alone are worth
    c.round.generated = True
    # tasks the self-play data does not train, e.g. ("oracle_answer", "oracle_request"): the Oracle then
    # learns only from the human-style data, not from its own answers in the kept games
    c.round.generated_skip_tasks = ()
    # overrides of `train` for R1.. (R(k) starts from R(k-1)'s weights with a fresh schedule)
    c.round.overrides = ("optim.lr=5e-4", "optim.muon_lr=0.005", "optim.warmup_frac=0.1", "train.eval_every=0",
                         "train.ckpt_every=100")

    c.selfplay = ml_collections.ConfigDict()
    c.selfplay.split = "unlabeled"
    c.selfplay.games_per_image = 2
    c.selfplay.max_records = 0  # 0 = the whole pool
    c.selfplay.min_iou = 0.5
    c.selfplay.chunk = 256
    c.selfplay.caption = True
    # beyond the paper: keep a hit game only if each answer takes one of the alternatives its question
    # offers (a "top or bottom?" answered "the one on the right." is dropped): R0's Oracle answers 2 in 3
    # such questions beside the question (analysis/oracle_answers.py)
    c.selfplay.answers_fit = False
    # beyond the paper, an upper bound of the loop: the world's truthful scripted user (the pool's scene
    # graphs) states the requests and answers in self-play instead of R(k-1)'s Oracle
    c.selfplay.oracle_user = False
    # beyond the paper: keep a hit game only if it has a turn and R(k-1)'s Guesser on the request alone
    # misses (in 71% of R1's kept games the request alone grounds the target: they teach no answer)
    c.selfplay.dialogue_needed = False
    c.selfplay.devices = "1"  # local devices sharing each self-play call's rows ('all': a host's accelerators)

    c.polish = ml_collections.ConfigDict()
    c.polish.enabled = True
    c.polish.llm = "local"  # local | local:FILE.gguf | openai:MODEL@URL | identity (no LLM: a control)
    # polish the first N kept games (0 = all); the rest train raw. The local 135M LLM takes about 7 s a
    # game for the four steps line by line (shared-prefix prefill) and 12-16 s whole-dialogue on 2 CPU
    # cores (BENCHMARKS.md, Polishing): a round's ~5000 kept games would take 10-20 h.
    c.polish.max_games = 64
    c.polish.fallback = "raw"  # a polished game with no accepted rewrite: raw | drop
    c.polish.rewrite = "dialogue"  # dialogue | lines: each utterance rewritten alone (small LLMs; polish --rewrite)
    c.polish.num_scenarios = 3
    c.polish.max_tokens = 96  # a rewrite of the tabletop's 1-3 turn dialogues fits in ~40-70 tokens
    c.polish.llm_batch = 64  # a 64-row decode step costs about a 32-row one here
    c.polish.chunk = 64
    c.polish.min_iou = 0.5  # the round's Guesser must still ground a rewrite on the target

    c.eval = ml_collections.ConfigDict()
    c.eval.val = "val"  # split for the Guesser's val MT-VG
    c.eval.test = "test"  # split for the full protocol (MT-VQG/VQA, MT-VG, IVG with the model and the user)
    c.eval.hri = "hri"  # the HRI bench split ("" = none)
    c.eval.max_examples = 0  # 0 = whole splits
    c.eval.text_metrics = "BLEU-1,BLEU-4,ROUGE-L,METEOR,CIDEr"  # COCO metrics of MT-VQG / VQA (SPICE needs a download)
    c.eval.crossval = True  # Table 3: each round's Questioner/Guesser with R0's Oracle and the reverse

    if arg == "smoke":  # R0 -> R2 of a minute-sized model on a small world, for the tests
        c.world = ""  # WORKDIR/world
        c.world_size = "small"
        t = c.train
        t.model.update(d_model=32, num_heads=2, enc_layers=1, dec_layers=1, ffn_dim=64, resnet_width=8,
                       resnet_stages=2, image_size=16, max_enc_text_len=64, max_dec_len=24, vocab_size=1152)
        t.tokenizer.vocab_size = 1104
        t.train.update(total_steps=4, time_budget_s=0.0, log_every=2, eval_every=0, ckpt_every=2, compile_cache="")
        t.data.update(batch_size=8, num_workers=0, bucket_window=0, batch_shapes=())
        c.round.min_steps = 2
        c.round.steps = 2
        c.round.overrides = ("train.eval_every=0", "train.ckpt_every=2")
        c.selfplay.max_records = 8
        c.selfplay.min_iou = -1.0  # keep every game: a 4-step model hits nothing, and the data must flow
        c.polish.min_iou = -1.0
        c.selfplay.chunk = 4
        c.polish.llm = "identity"
        c.polish.max_games = 4
        c.polish.chunk = 2
        c.eval.max_examples = 8
        c.eval.text_metrics = "BLEU-1"
    return c
