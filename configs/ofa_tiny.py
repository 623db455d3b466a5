"""OFA-tiny's shape: d_model 256, 4 + 4 layers, 4 heads, FFN 1024, NormFormer, OFA's relative-position
tables, ResNet-50 to stage 3 with BatchNorm, 128 px images (an 8x8 grid of image tokens), encoder text 32,
decoder 16, batch 32, float32, AdamW, label smoothing 0.1.

The train step at this shape is a benchmark (the PyTorch OFA implementation's tiny model runs the same step):

  python -m benchmarks.bench_train --config configs/ofa_tiny.py --steps 5
  python -m benchmarks.profile_step --config configs/ofa_tiny.py --steps 3

and a tiny model for real data (the public mixture of configs/sinvig_huge.py, its records and tokenizer):

  python -m sinvig_jax.train --config configs/ofa_tiny.py --workdir workdirs/ofa_tiny \
      --config.data.dir=data/records
"""

import ml_collections

from configs import common
from sinvig_jax.models.sizes import get_model_config


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = common.base_config()
    c.model = get_model_config("tiny")
    c.model.image_size = 128
    c.model.max_enc_text_len = 32
    c.model.max_dec_len = 16
    c.model.norm = "batch"  # OFA's (pretrained) backbone norm; running statistics in `batch_stats`
    c.model.rel_pos_bias = True
    c.model.normformer = True
    c.model.dtype = "float32"
    # The ResNet's convolutions as dots: the same parameters and arithmetic, ~1.6x faster a train step on
    # XLA:CPU at this shape (bench_train --vs "model.conv_impl=lax"); XLA's own convolution elsewhere.
    c.model.conv_impl = "dot"

    c.tokenizer.path = "data/records/tokenizer.model"
    c.tokenizer.vocab_size = c.model.vocab_size

    c.data.dir = "data/records"
    # Weights are epochs per round (configs/sinvig_huge.py's public mixture).
    c.data.mixture = {"invig_train": 0.1, "guesswhat_train": 0.1, "refcoco_train": 0.1, "visdial_train": 0.1}
    c.data.val = "invig_val"
    c.data.batch_size = 32
    c.data.num_workers = 2

    c.optim.name = "adamw"
    c.optim.lr = 1e-4
    c.optim.schedule = "polynomial"
    c.optim.warmup_frac = 0.06
    c.optim.weight_decay = 0.01
    c.optim.clip_norm = 1.0

    c.train.total_steps = 50_000
    c.train.label_smoothing = 0.1
    c.train.log_every = 50
    c.train.eval_every = 2000
    c.train.ckpt_every = 1000
    c.train.compile_cache = "~/.cache/sinvig_jax/xla"

    c.mesh.data = -1
    c.mesh.fsdp = 1
    return c
