"""Model size variants: `get_model_config(variant) -> ConfigDict` (what configs put in `config.model`).

Paper-family variants follow OFA (huge = the SInViG/TiO 900M model). Their vocab_size is OFA's
59457 (text BPE + 1000 location bins + 8192 image codes) rounded up to a multiple of 128 (59520;
+63 rows, 0.08M params at huge) so parameter counts stay comparable with the published ones;
a real run sets vocab_size to its tokenizer's size. All variants truncate the ResNet after
stage 3 (stride 16; 1024 channels for bottleneck nets), as OFA does.

Norm default is GroupNorm ('group'): batch-size independent, no `batch_stats` to thread through
a sharded trainer. OFA used (pretrained) BatchNorm; set norm='batch' or 'frozen_batch' for that.

'tabletop_tiny' is sized for CPU training on the tabletop world (vocab 2048 = 4 specials +
1000 bins + ~1000 text pieces): ResNet-18-style basic blocks, width 16, 3 stages on 64 px images
(4x4 = 16 image tokens; configs/tabletop_tiny.py trains it at the world's native 96 px, 6x6, with
an FFN of 256, no dropout and no NormFormer extras),
1.4M params, 0.56 GFLOP per training example at full lengths (16 + 96
encoder, 32 decoder tokens; ~70% of it is the 96 encoder text tokens). Measured jitted AdamW
train step at batch 32 on this project's 2 shared CPU cores: ~105 examples/s (300 ms/step) at
best, 40-60 examples/s under load from other jobs -- short of 300/s; padding the encoder text to
the batch's longest prompt instead of max_enc_text_len is the cheapest lever.
"""

from __future__ import annotations

import ml_collections

OFA_VOCAB_SIZE = 59457
PAPER_VOCAB_SIZE = 59520  # OFA_VOCAB_SIZE rounded up to a multiple of 128

# variant -> (d_model, enc_layers, dec_layers, heads, ffn, resnet_depth, image_size)
_PAPER = {
    "huge": (1280, 24, 12, 16, 5120, 152, 512),
    "large": (1024, 12, 12, 16, 4096, 152, 480),
    "base": (768, 6, 6, 12, 3072, 101, 384),
    "medium": (512, 4, 4, 8, 2048, 101, 256),
    "tiny": (256, 4, 4, 4, 1024, 50, 256),
}
# Published OFA parameter counts (millions), for summary / tests.
OFA_PARAMS_M = {"huge": 930, "large": 472, "base": 182, "medium": 93, "tiny": 33}
VARIANTS = (*_PAPER, "tabletop_tiny")


def _base() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.variant = ""
    c.vocab_size = PAPER_VOCAB_SIZE
    c.d_model = 256
    c.num_heads = 4
    c.enc_layers = 4
    c.dec_layers = 4
    c.ffn_dim = 1024
    c.dropout = 0.1
    c.drop_path = 0.1
    c.normformer = True  # LN after attention, LN on FFN hidden, per-head scale
    c.resnet_depth = 50
    c.resnet_width = 64
    c.resnet_stages = 3
    c.resnet_stem = "conv"  # 'conv' (7x7/2 + max pool, as OFA) | 'patch' (4x4/4): models/resnet.py STEMS
    c.conv_impl = "lax"  # ResNet convolutions: 'lax' (XLA's) | 'dot' (one dot each; models/resnet.py CONV_IMPLS)
    c.norm = "group"  # 'group' | 'batch' | 'frozen_batch' (see module docstring)
    c.norm_groups = 32  # GroupNorm groups at most: gcd(norm_groups, channels) (models/resnet.py)
    c.image_size = 256
    c.max_enc_text_len = 512
    c.max_dec_len = 256
    c.dtype = "bfloat16"  # compute dtype
    c.param_dtype = "float32"
    c.smooth_bin_init = False  # location-token embeddings smooth in the bin index (encdec.py)
    c.image_pos = "learned"  # 'learned' | 'bins': image grid positions start as location tokens (encdec.py)
    c.region_heads = False  # dense grounding heads on the image tokens, trained by train.region_loss_weight
    c.candidate_head = False  # with region_heads: per cell, still a candidate after the prompt's dialogue?
    c.relation_head = False  # with region_heads: per cell, its rank among its label's objects and what it is nearest to
    c.reply_embed = False  # each utterance's tokens also get a projection of the next one's mean embedding
    c.turn_markers = ()  # with reply_embed: the speaker markers' token ids; train fills them from the tokenizer
    c.rel_pos_bias = False  # OFA's per-layer relative-position bias tables (models/layers.py)
    c.qk_norm = False  # RMSNorm on each head's queries and keys (models/layers.py)
    c.ffn_activation = "gelu"  # 'gelu' (tanh form) | 'relu2' (squared ReLU)
    c.zero_init_out = False  # attention output and FFN second matrices start at zero
    c.remat = False  # nn.remat each layer (policy nothing_saveable)
    c.scan = False  # nn.scan over layers (params get a leading layer axis)
    return c


def get_model_config(variant: str) -> ml_collections.ConfigDict:
    """Model ConfigDict for one of VARIANTS."""
    c = _base()
    c.variant = variant
    if variant in _PAPER:
        d, enc, dec, heads, ffn, depth, size = _PAPER[variant]
        c.d_model, c.enc_layers, c.dec_layers, c.num_heads, c.ffn_dim = d, enc, dec, heads, ffn
        c.resnet_depth, c.image_size = depth, size
        c.drop_path = 0.2 if variant in ("huge", "large") else 0.1
        if variant in ("huge", "large"):  # memory and compile time at scale
            c.remat = True
            c.scan = True
    elif variant == "tabletop_tiny":
        c.vocab_size = 2048
        c.d_model = 128
        c.num_heads = 4
        c.enc_layers = 2
        c.dec_layers = 2
        c.ffn_dim = 512
        c.dropout = 0.1
        c.drop_path = 0.0
        c.resnet_depth = 18
        c.resnet_width = 16
        c.resnet_stages = 3
        c.image_size = 64
        c.max_enc_text_len = 96
        c.max_dec_len = 32
        c.dtype = "float32"
    else:
        raise ValueError(f"unknown model variant {variant!r}; expected one of {VARIANTS}")
    return c
