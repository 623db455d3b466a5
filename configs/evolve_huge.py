"""Self-evolution at paper scale: the ~930M model (configs/sinvig_huge.py) on the public records, self-play
on an unlabeled pool, polishing through an OpenAI-compatible server, three rounds R0 -> R2.

Every host runs the same command on shared storage (launch/multihost.sh sets the cluster up):

  python -m sinvig_jax.evolve --config configs/evolve_huge.py --workdir /shared/evolve --multihost \\
      --config.r0_checkpoint=/shared/sinvig_r0 \\
      --config.polish.llm=openai:Qwen2.5-72B-Instruct@http://llm-server:8000/v1

Each host plays and polishes its shard of the pool (`selfplay --shard`, `polish --shard`), every
accelerator of the host sharing each self-play call's rows (`selfplay --devices all`); every host
trains (FSDP over all devices); host 0 merges, mixes and evaluates. The records come from
`python -m data_pipelines.convert ...` (docs/DATASETS.md): `config.world` holds invig_*, guesswhat_*,
refcoco_*, visdial_* and the pool `<selfplay.split>.arrayrecord`.

`:smoke` is the same loop, the same code paths and file layout, with a tiny model on a small tabletop
world standing in for the records, the `identity` polisher standing in for the server: a check that runs
on one CPU machine in minutes.
"""

import ml_collections

from configs import evolve_tabletop, sinvig_huge


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = evolve_tabletop.get_config()
    c.world = "data/records"
    c.world_size = "none"  # real records, converted beforehand; nothing is generated
    c.train = sinvig_huge.get_config()
    c.dialogue_sources = ("invig_train", "guesswhat_train", "visdial_train")
    c.rounds = 2

    c.round.steps = 0  # from the epochs: generated data 1 epoch, every other source 0.1 (the paper)
    c.round.min_steps = 1000
    c.round.overrides = ("train.eval_every=0", "train.ckpt_every=1000")

    c.selfplay.split = "pool_sa1b_openimages"  # records of the unlabeled pool (boxes, no request)
    c.selfplay.games_per_image = 1
    c.selfplay.chunk = 1024
    c.selfplay.devices = "all"  # every accelerator of a host plays: each call's rows split over them

    c.polish.llm = "openai:Qwen2.5-72B-Instruct@http://127.0.0.1:8000/v1"
    c.polish.max_games = 0  # every kept game
    c.polish.max_tokens = 256
    c.polish.chunk = 512  # prompts per batched step (the client sends them concurrently)

    c.eval.val = "invig_val"
    c.eval.test = "invig_test"
    c.eval.hri = ""  # the tabletop HRI bench needs its scripted users; people rate models with hri_app
    c.eval.text_metrics = "BLEU-1,BLEU-4,ROUGE-L,METEOR,CIDEr"

    if arg == "smoke":  # the paper-scale training options (Adam, polynomial decay, scan, remat, bf16) at a tiny size
        s = evolve_tabletop.get_config("smoke")
        c.world, c.world_size = s.world, s.world_size
        c.train.model.update(d_model=32, num_heads=2, enc_layers=2, dec_layers=1, ffn_dim=64, resnet_width=8,
                             resnet_stages=2, resnet_depth=18, image_size=16, max_enc_text_len=64,
                             max_dec_len=24, vocab_size=1152)
        c.train.tokenizer.vocab_size = s.train.tokenizer.vocab_size
        c.train.data.mixture = {"train": 1.0, "refer": 1.0}  # assigned: update() would merge into the records'
        c.train.data.update(val="val", batch_size=8, num_workers=0)
        c.train.train.update(total_steps=4, log_every=2, eval_every=0, ckpt_every=2)
        c.train.mesh.fsdp = 1
        c.dialogue_sources = ("train",)
        c.round, c.selfplay, c.polish, c.eval = s.round, s.selfplay, s.polish, s.eval
        c.eval.hri = ""
    return c
