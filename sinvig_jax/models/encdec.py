"""The OFA/TiO-style encoder-decoder: ResNet image tokens + text tokens -> encoder; decoder -> logits.

Parameter tree (`variables['params']`):
  resnet/...                      vision backbone (`resnet.py`)
  token_embed/embedding [V, D]    shared by encoder input, decoder input and output projection
  encoder/image_proj, image_row_pos [G, D], image_col_pos [G, D], text_pos [Le, D],
          type_embed [2, D], image_ln, text_ln      (embeddings)
          with config.reply_embed also reply_proj/kernel [D, D] (zero at init)
  encoder/layer_{i}/...  or  encoder/layers/... with a leading [L] axis when config.scan
      with config.rel_pos_bias also text_rel_pos [511, H], image_rel_pos [(2G-1)^2, H]
  encoder/final_ln
  decoder/pos_embed [Ld, D], embed_ln, layer_{i} | layers (+ text_rel_pos [511, H]), final_ln
`variables['batch_stats']` exists only for norm='batch'/'frozen_batch'.

Usage:
  model = build_model(config.model)
  variables = init_variables(model, jax.random.key(0))           # or jax.eval_shape(...)
  logits = model.apply(variables, images, enc_tokens, dec_inputs, train=False)
  enc_out, enc_mask = model.apply(variables, images, enc_tokens, method=model.encode)
  cache = init_cache(model, variables['params'], enc_out, enc_mask, max_dec_len)
  tokens_to_logits = make_tokens_to_logits(model, variables['params'])
  logits_step, cache = tokens_to_logits(ids[B, 1], cache, step)   # step: see the function
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections

from sinvig_jax.constants import BIN_OFFSET, NUM_BINS, PAD_ID, RELATION_RANKS
from sinvig_jax.models.layers import (
    DecoderLayer,
    EncoderLayer,
    drop_path_rates,
    encoder_rel_index,
    layer_norm,
    text_rel_buckets,
)
from sinvig_jax.models.resnet import ResNet, resnet_stride

pos_init = nn.initializers.normal(stddev=0.02)


def _layer_stack(layer_cls: type[nn.Module], config: Any, num_layers: int, rate_index: int,
                 num_args: int, **layer_kw: Any) -> Callable[..., jnp.ndarray]:
    """Returns run(x, *args) applying `num_layers` layers as layer(x, *args') where args' is args
    with the layer's drop-path rate inserted at `rate_index` (all other args are shared).

    config.remat wraps each layer in nn.remat (nothing saved: activations recomputed in backward);
    config.scan runs one nn.scan over the layers named `layers`, so params get a leading layer
    axis and the cache a layer axis at position 1 (the batch stays first for beam search);
    otherwise the layers are `layer_{i}`.
    """
    cls = layer_cls
    if config.remat:
        cls = nn.remat(cls, policy=jax.checkpoint_policies.nothing_saveable,
                       prevent_cse=not config.scan)
    rates = drop_path_rates(config.drop_path, num_layers)
    insert = lambda args, rate: (*args[:rate_index], rate, *args[rate_index:])
    if config.scan:
        in_axes = tuple(0 if i == rate_index else nn.broadcast for i in range(num_args))
        stack = nn.scan(cls, variable_axes={"params": 0, "cache": 1},
                        split_rngs={"params": True, "dropout": True}, in_axes=in_axes,
                        length=num_layers)(config, name="layers", **layer_kw)

        def run_scanned(x: jnp.ndarray, *args: Any) -> jnp.ndarray:
            return stack(x, *insert(args, jnp.asarray(rates, jnp.float32)))[0]

        return run_scanned
    layers = [cls(config, name=f"layer_{i}", **layer_kw) for i in range(num_layers)]

    def run_loop(x: jnp.ndarray, *args: Any) -> jnp.ndarray:
        for layer, rate in zip(layers, rates, strict=True):
            x, _ = layer(x, *insert(args, rate))
        return x

    return run_loop


class Encoder(nn.Module):
    """ResNet features [B,h,w,C] + text tokens [B,L] -> (enc_out [B, h*w+L, D], mask [B, h*w+L])."""

    config: Any
    shared_embed: nn.Module

    @nn.compact
    def __call__(self, feats: jnp.ndarray, tokens: jnp.ndarray, *, train: bool = False
                 ) -> tuple[jnp.ndarray, jnp.ndarray]:
        c = self.config
        dtype, param_dtype = jnp.dtype(c.dtype), jnp.dtype(c.param_dtype)
        d = c.d_model
        b, h, w, _ = feats.shape
        grid = c.image_size // resnet_stride(c.resnet_stages)
        if h > grid or w > grid:
            raise ValueError(f"image grid {h}x{w} exceeds position table {grid} (image_size "
                             f"{c.image_size})")
        if tokens.shape[1] > c.max_enc_text_len:
            raise ValueError(f"encoder text length {tokens.shape[1]} > {c.max_enc_text_len}")
        param = lambda name, shape, init=pos_init: self.param(name, init, shape, param_dtype)
        if c.get("image_pos", "learned") == "bins":
            col_init, row_init = bin_position_inits(self.shared_embed.embedding, grid)
            row, col = param("image_row_pos", (grid, d), row_init), param("image_col_pos", (grid, d), col_init)
        else:
            row, col = param("image_row_pos", (grid, d)), param("image_col_pos", (grid, d))
        text_pos = param("text_pos", (c.max_enc_text_len, d))
        type_embed = param("type_embed", (2, d))  # 0 = text, 1 = image

        img = nn.Dense(d, dtype=dtype, param_dtype=param_dtype, name="image_proj")(
            feats.astype(dtype))
        img = img + (row[:h, None, :] + col[None, :w, :] + type_embed[1]).astype(dtype)
        img = layer_norm("image_ln", dtype, param_dtype)(img.reshape(b, h * w, d))
        embeds = self.shared_embed(tokens)
        txt = embeds + (text_pos[: tokens.shape[1]] + type_embed[0]).astype(dtype)
        if c.get("reply_embed", False):  # each utterance's tokens also carry what the next one says
            near = reply_means(embeds, tokens, c.turn_markers)
            txt = txt + nn.Dense(d, use_bias=False, dtype=dtype, param_dtype=param_dtype,
                                 kernel_init=nn.initializers.zeros, name="reply_proj")(near)
        txt = layer_norm("text_ln", dtype, param_dtype)(txt)

        x = jnp.concatenate([img, txt], axis=1)
        mask = jnp.concatenate([jnp.ones((b, h * w), bool), tokens != PAD_ID], axis=1)
        x = nn.Dropout(c.dropout)(x, deterministic=not train)
        rel_index = (encoder_rel_index(h, w, grid, tokens.shape[1])
                     if c.get("rel_pos_bias", False) else None)
        run = _layer_stack(EncoderLayer, c, c.enc_layers, 1, 3, deterministic=not train,
                           image_grid=grid)
        x = run(x, mask[:, None, None, :], rel_index)
        out = layer_norm("final_ln", dtype, param_dtype)(x)
        return out, mask


def needs_turn_markers(model_config: Any) -> bool:
    """Whether this model finds the utterances in its prompt (model.reply_embed), so that
    model.turn_markers must hold the tokenizer's speaker markers."""
    return bool(model_config.get("reply_embed", False))


SHAPE_ONLY_MARKERS = ((1,), (2,))  # for parameter counts and FLOPs without a tokenizer: the ids change neither


def fill_shape_only_markers(model_config: Any) -> None:
    """Gives a model that needs speaker markers and has none `SHAPE_ONLY_MARKERS`, where no tokenizer is
    read (parameter counts, FLOPs, steps on random tokens): its shapes and costs do not depend on them."""
    if needs_turn_markers(model_config) and not model_config.get("turn_markers", ()):
        model_config.turn_markers = SHAPE_ONLY_MARKERS


def _starts(tokens: jnp.ndarray, ids: Any) -> jnp.ndarray:
    """bool [B, L]: where the id sequence `ids` starts (nowhere in a row shorter than it)."""
    hit = jnp.ones(tokens.shape, bool)
    if len(ids) > tokens.shape[1]:
        return ~hit
    for j, i in enumerate(ids):
        shifted = jnp.pad(tokens[:, j:], ((0, 0), (0, j)), constant_values=-1)
        hit &= shifted == int(i)
    return hit


def utterance_index(tokens: jnp.ndarray, markers: Any) -> jnp.ndarray:
    """Per encoder token, int32 [B, L]: the index of the utterance it belongs to.

    An utterance starts at a speaker marker, `markers[s]` being the token ids of speaker s's (the
    prompt's "human:" and "agent:", `prompts.speaker_markers`). The index is 1 for the oldest
    utterance, 2 for the next, ...; tokens before the first marker (the instruction header) get 0;
    the closing tokens after the newest utterance (its quote, an Oracle's region) count as part of
    it. Computed from the ids alone, so every caller of `encode` gets it without another input. A
    marker's words written inside an utterance's text would start a new one; the
    prompts this model reads never hold one.
    """
    if not markers:
        raise ValueError("model.reply_embed needs model.turn_markers, the token ids of the speaker markers "
                         "(train fills them from the tokenizer: prompts.speaker_markers)")
    start = jnp.zeros(tokens.shape, bool)  # where a speaker marker starts
    for ids in markers:
        start |= _starts(tokens, ids)
    return jnp.cumsum(start, axis=1).astype(jnp.int32)  # utterances begun so far


def reply_means(embeds: jnp.ndarray, tokens: jnp.ndarray, markers: Any) -> jnp.ndarray:
    """[B, L, D]: at every token of utterance u, the mean embedding of utterance u + 1's tokens (its
    reply: a question's answer, an answer's next question); zero where there is none, for the header
    and for padding. What `model.reply_embed` projects and adds, so that a question's own tokens say
    whether it was answered yes or no (`utterance_index` finds the utterances)."""
    index = utterance_index(tokens, markers)
    n = tokens.shape[1]
    words = tokens != PAD_ID
    member = (index[..., None] == jnp.arange(1, n + 1)) & words[..., None]  # [B, L, U]
    count = member.sum(axis=1)  # [B, U] tokens per utterance
    sums = jnp.einsum("blu,bld->bud", member.astype(embeds.dtype), embeds)
    means = sums / jnp.maximum(count, 1)[..., None].astype(embeds.dtype)  # [B, U, D], utterance u at u - 1
    other = index + 1  # the reply's index, at position other - 1
    at = jnp.clip(other - 1, 0, n - 1)
    has = (index > 0) & (other <= n) & (jnp.take_along_axis(count, at, axis=1) > 0) & (tokens != PAD_ID)
    reply = jnp.take_along_axis(means, at[..., None], axis=1)
    return jnp.where(has[..., None], reply, 0).astype(embeds.dtype)


def bin_position_inits(embedding: jnp.ndarray, grid: int) -> tuple[Callable, Callable]:
    """Initialisers (col, row) for the image grid's position tables from the location tokens.

    Column j starts as the embedding of the location token of its centre's x, (j + 0.5) / grid,
    times sqrt(d_model) (unit per-element scale, like the projected image features it is added to);
    row i likewise for y, turned by a fixed random rotation so x and y stay apart (without it
    cell (i, j) and (j, i) would get the same vector). With the output projection tied to the
    embedding, an image token then carries its coordinates in the very space the Guesser's
    location tokens are read from, which a model trained from scratch otherwise has to discover
    (measured in BENCHMARKS.md). The tables are ordinary learned parameters afterwards.
    """
    centres = (jnp.arange(grid) + 0.5) / grid
    ids = BIN_OFFSET + jnp.round(centres * (NUM_BINS - 1)).astype(jnp.int32)
    d = embedding.shape[-1]

    def col_init(key, shape, dtype=jnp.float32):
        del key
        return (embedding[ids] * jnp.sqrt(d)).astype(dtype).reshape(shape)

    def row_init(key, shape, dtype=jnp.float32):
        rot, _ = jnp.linalg.qr(jax.random.normal(key, (d, d), jnp.float32))
        return (embedding[ids].astype(jnp.float32) @ rot * jnp.sqrt(d)).astype(dtype).reshape(shape)

    return col_init, row_init


class Decoder(nn.Module):
    """dec_inputs [B,T] (+ encoder output) -> hidden [B,T,D]; cached one-step mode if decode."""

    config: Any
    shared_embed: nn.Module

    @nn.compact
    def __call__(self, dec_inputs: jnp.ndarray, enc_out: jnp.ndarray | None,
                 enc_mask: jnp.ndarray | None, *, train: bool = False, decode: bool = False
                 ) -> jnp.ndarray:
        c = self.config
        dtype, param_dtype = jnp.dtype(c.dtype), jnp.dtype(c.param_dtype)
        t = dec_inputs.shape[1]
        if t > c.max_dec_len:  # also guards init_cache: positions beyond the table would clamp
            raise ValueError(f"decoder length {t} > max_dec_len {c.max_dec_len}")
        pos_table = self.param("pos_embed", pos_init, (c.max_dec_len, c.d_model), param_dtype)
        position = jnp.zeros((), jnp.int32)
        stepping = False
        if decode:
            # The cache holds the next position (one scalar for all layers) and the encoder mask,
            # so a decoding loop only needs (ids, cache). The first call (no cache yet) prefills.
            stepping = self.has_variable("cache", "position")
            pos_var = self.variable("cache", "position", lambda: jnp.zeros((), jnp.int32))
            mask_var = self.variable("cache", "enc_mask", lambda: enc_mask)
            if stepping:
                if t != 1:
                    raise ValueError("cached decoding takes one token per call")
                position = pos_var.value
                pos_var.value = position + 1
                enc_mask = mask_var.value
                pos = jax.lax.dynamic_slice_in_dim(pos_table, position, 1)[None]
            else:
                pos = pos_table[None, :t]
        else:
            pos = pos_table[None, :t]
        x = self.shared_embed(dec_inputs) + pos.astype(dtype)
        x = layer_norm("embed_ln", dtype, param_dtype)(x)
        x = nn.Dropout(c.dropout)(x, deterministic=not train)
        rel_index = None
        if c.get("rel_pos_bias", False):
            # A step's query sits at `position`; its keys are the cache slots, which number at
            # most max_dec_len (attention drops the columns beyond the cache length).
            keys = jnp.arange(c.max_dec_len if stepping else t)
            rel_index = text_rel_buckets((position + jnp.arange(t))[:, None] - keys[None, :])
        run = _layer_stack(DecoderLayer, c, c.dec_layers, 2, 5, deterministic=not train,
                           decode=decode)
        x = run(x, enc_out, enc_mask[:, None, None, :], position, rel_index)
        return layer_norm("final_ln", dtype, param_dtype)(x)


def smooth_bin_embedding_init(base_init, bin_offset: int = BIN_OFFSET, num_bins: int = NUM_BINS, num_freqs: int = 16):
    """Initialiser giving the 1000 location tokens embeddings that vary smoothly with the bin index.

    Rows bin_offset..bin_offset+num_bins-1 become a fixed random projection of Fourier features
    [sin(pi f v), cos(pi f v)], v = i/999, f = 1..num_freqs, scaled to the base init's norm; other rows
    keep `base_init`. With the output projection tied to the embedding, neighbouring bins then start
    with similar logits, so a model trained from scratch gets credit for nearly-right boxes early
    (OFA instead starts from pretrained location embeddings). Off by default (config
    `model.smooth_bin_init`).
    """

    def init(key, shape, dtype=jnp.float32):
        k1, k2 = jax.random.split(key)
        table = base_init(k1, shape, dtype)
        vocab, dim = shape
        if vocab < bin_offset + num_bins:
            return table
        v = jnp.arange(num_bins, dtype=jnp.float32)[:, None] / (num_bins - 1)
        f = jnp.arange(1, num_freqs + 1, dtype=jnp.float32)[None, :]
        feats = jnp.concatenate([jnp.sin(jnp.pi * f * v), jnp.cos(jnp.pi * f * v)], -1)  # [bins, 2F]
        proj = jax.random.normal(k2, (2 * num_freqs, dim)) / jnp.sqrt(2 * num_freqs)
        rows = feats @ proj
        rows = rows / jnp.linalg.norm(rows, axis=-1, keepdims=True) * jnp.sqrt(dim) * dim**-0.5
        return table.at[bin_offset:bin_offset + num_bins].set(rows.astype(dtype))

    return init


class EncoderDecoder(nn.Module):
    """See the module docstring and docs/DESIGN.md for the API."""

    config: Any  # ml_collections.FrozenConfigDict from sizes.get_model_config

    def setup(self) -> None:
        c = self.config
        dtype, param_dtype = jnp.dtype(c.dtype), jnp.dtype(c.param_dtype)
        self.resnet = ResNet(depth=c.resnet_depth, width=c.resnet_width,
                             num_stages=c.resnet_stages, norm=c.norm, groups=c.get("norm_groups", 32),
                             stem=c.get("resnet_stem", "conv"), conv_impl=c.get("conv_impl", "lax"),
                             dtype=dtype, param_dtype=param_dtype)
        init = nn.initializers.normal(c.d_model**-0.5)
        if c.get("smooth_bin_init", False):
            init = smooth_bin_embedding_init(init)
        self.token_embed = nn.Embed(c.vocab_size, c.d_model, dtype=dtype, param_dtype=param_dtype,
                                    embedding_init=init)
        self.encoder = Encoder(c, self.token_embed)
        self.decoder = Decoder(c, self.token_embed)
        if c.get("region_heads", False):  # training-only dense grounding heads (`forward_with_regions`)
            self.region_box_proj = nn.Dense(4 * c.d_model, dtype=dtype, param_dtype=param_dtype,
                                            name="region_box_proj")
            self.region_target_proj = nn.Dense(1, dtype=dtype, param_dtype=param_dtype, name="region_target_proj")
            if c.get("candidate_head", False):
                self.region_cand_proj = nn.Dense(1, dtype=dtype, param_dtype=param_dtype, name="region_cand_proj")
            if c.get("relation_head", False):
                self.region_rank_proj = nn.Dense(2 * RELATION_RANKS, dtype=dtype, param_dtype=param_dtype,
                                                 name="region_rank_proj")
                self.region_near_proj = nn.Dense(c.d_model, dtype=dtype, param_dtype=param_dtype,
                                                 name="region_near_proj")

    def encode(self, images: jnp.ndarray, enc_tokens: jnp.ndarray, *, train: bool = False
               ) -> tuple[jnp.ndarray, jnp.ndarray]:
        """images float32 [B,H,W,3] in [-1,1], enc_tokens int32 [B,L] -> (enc_out, enc_mask)."""
        feats = self.resnet(images, train=train)
        return self.encoder(feats, enc_tokens, train=train)

    # `encode` in two halves, so the ResNet runs once per image however many prompts reuse it.
    def image_features(self, images: jnp.ndarray, *, train: bool = False) -> jnp.ndarray:
        """images float32 [B,H,W,3] in [-1,1] -> ResNet features [B,h,w,C] (the first half of `encode`)."""
        return self.resnet(images, train=train)

    def encode_features(self, feats: jnp.ndarray, enc_tokens: jnp.ndarray, *, train: bool = False
                        ) -> tuple[jnp.ndarray, jnp.ndarray]:
        """`encode` from precomputed `image_features`: (enc_out, enc_mask)."""
        return self.encoder(feats, enc_tokens, train=train)

    def decode(self, dec_inputs: jnp.ndarray, enc_out: jnp.ndarray | None,
               enc_mask: jnp.ndarray | None, *, train: bool = False, decode: bool = False
               ) -> jnp.ndarray:
        """-> float32 logits [B,T,V]. decode=True: cached mode (see `init_cache`)."""
        x = self.decoder(dec_inputs, enc_out, enc_mask, train=train, decode=decode)
        embedding = self.token_embed.embedding.astype(x.dtype)
        return jnp.einsum("btd,vd->btv", x, embedding, preferred_element_type=jnp.float32)

    def __call__(self, images: jnp.ndarray, enc_tokens: jnp.ndarray, dec_inputs: jnp.ndarray,
                 *, train: bool = False) -> jnp.ndarray:
        enc_out, enc_mask = self.encode(images, enc_tokens, train=train)
        if self.config.get("region_heads", False) and self.is_initializing():  # create the heads' params
            self._region_outputs(enc_out, images.shape[1], None)
        return self.decode(dec_inputs, enc_out, enc_mask, train=train)

    def region_logits(self, enc_out: jnp.ndarray, image_size: int, cells: jnp.ndarray | None = None
                      ) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
        """Dense grounding heads on the encoder's image tokens (config.region_heads; training only).

        -> (word_logits float32 [B, N, V] over the tied vocabulary: the words of the object
        centred in each of the N grid cells; bin_logits float32 [B, N, 4, NUM_BINS]: that object's
        x0 y0 x1 y1 location tokens; target_logits float32 [B, N]: which cell holds the centre of
        the object the prompt is about, a pointer over the grid). Word logits use the embedding
        itself, so an image token is pulled toward the embedding of the words that name its
        object: the space the request's tokens live in. The pointer needs the encoder to match
        the prompt's words (or region) to the image cells: the binding a Guesser trained from
        scratch otherwise learns last.

        cells int32 [B, K] (optional): word and bin logits for those cells only ([B, K, V] and
        [B, K, 4, NUM_BINS]; the pointer stays over all N): the cells that hold objects
        (losses.select_region_cells), a few of the N, where those two heads cost most of their FLOPs.
        """
        img = self._image_tokens(enc_out, image_size)
        target = self.region_target_proj(img)[..., 0].astype(jnp.float32)
        if cells is not None:
            img = jnp.take_along_axis(img, cells[..., None], axis=1)
        b, n, d = img.shape
        embedding = self.token_embed.embedding.astype(img.dtype)
        words = jnp.einsum("bnd,vd->bnv", img, embedding, preferred_element_type=jnp.float32)
        q = self.region_box_proj(img).reshape(b, n, 4, d)
        bins = embedding[BIN_OFFSET:BIN_OFFSET + NUM_BINS]
        return words, jnp.einsum("bncd,vd->bncv", q, bins, preferred_element_type=jnp.float32), target

    def candidate_logits(self, enc_out: jnp.ndarray, image_size: int) -> jnp.ndarray:
        """Candidate head (config.candidate_head, with region_heads; training only): float32 [B, N], per
        grid cell the logit that its object is still consistent with the request and the dialogue
        in the prompt. Where the pointer asks only for the target once the dialogue has singled it
        out, this asks at every prefix, for every object: what the request's words and each answer
        (a colour, "no", "second from the left") do to the set, the state a Questioner and a stop
        predictor need too."""
        return self.region_cand_proj(self._image_tokens(enc_out, image_size))[..., 0].astype(jnp.float32)

    def relation_logits(self, enc_out: jnp.ndarray, image_size: int, cells: jnp.ndarray | None = None
                        ) -> tuple[jnp.ndarray, jnp.ndarray]:
        """Relation head (config.relation_head, with region_heads; training only), on the grid cells or on
        `cells` [B, K] as `region_logits`: (rank_logits float32 [B, K, 2, RELATION_RANKS], the rank of
        the cell's object among the objects of its label from the left and from the right; near_logits
        float32 [B, K, V] over the tied vocabulary, the labels of the objects it is the nearest of its
        label to). What the ordinal and proximity clues ("the second cup from the left", "the cup near
        the bowl") ask of a cell, as a property of the cell that the prompt's words can then select,
        as the word head does for colours and categories (input_pipeline.relation_targets)."""
        img = self._image_tokens(enc_out, image_size)
        if cells is not None:
            img = jnp.take_along_axis(img, cells[..., None], axis=1)
        b, n, _ = img.shape
        rank = self.region_rank_proj(img).reshape(b, n, 2, RELATION_RANKS).astype(jnp.float32)
        embedding = self.token_embed.embedding.astype(img.dtype)
        near = jnp.einsum("bnd,vd->bnv", self.region_near_proj(img), embedding, preferred_element_type=jnp.float32)
        return rank, near

    def _image_tokens(self, enc_out: jnp.ndarray, image_size: int) -> jnp.ndarray:
        """The encoder outputs of the image grid (they come first, row-major)."""
        return enc_out[:, :(image_size // resnet_stride(self.config.resnet_stages)) ** 2]

    def forward_with_regions(self, images: jnp.ndarray, enc_tokens: jnp.ndarray, dec_inputs: jnp.ndarray,
                             *, train: bool = False, region_cells: jnp.ndarray | None = None
                             ) -> tuple[jnp.ndarray, ...]:
        """`__call__` plus `region_logits` (on `region_cells` if given) from the same encoder pass:
        (logits, word_logits, bin_logits, target_logits), then candidate_logits with
        config.candidate_head, then relation_logits (on `region_cells`) with config.relation_head."""
        enc_out, enc_mask = self.encode(images, enc_tokens, train=train)
        return (self.decode(dec_inputs, enc_out, enc_mask, train=train),
                *self._region_outputs(enc_out, images.shape[1], region_cells))

    def _region_outputs(self, enc_out: jnp.ndarray, image_size: int, cells: jnp.ndarray | None
                        ) -> tuple[jnp.ndarray, ...]:
        """The region heads' logits in `forward_with_regions`' order."""
        c = self.config
        cands = (self.candidate_logits(enc_out, image_size),) if c.get("candidate_head", False) else ()
        rels = self.relation_logits(enc_out, image_size, cells) if c.get("relation_head", False) else ()
        return (*self.region_logits(enc_out, image_size, cells), *cands, *rels)


def build_model(model_config: ml_collections.ConfigDict) -> EncoderDecoder:
    """EncoderDecoder from `config.model` (a sizes.get_model_config ConfigDict)."""
    return EncoderDecoder(ml_collections.FrozenConfigDict(model_config))


def dummy_inputs(config: Any, batch_size: int = 1, enc_len: int | None = None,
                 dec_len: int | None = None, abstract: bool = False) -> tuple[Any, Any, Any]:
    """(images, enc_tokens, dec_inputs) of the configured shapes (ShapeDtypeStructs if abstract)."""
    shapes = [((batch_size, config.image_size, config.image_size, 3), jnp.float32),
              ((batch_size, enc_len or config.max_enc_text_len), jnp.int32),
              ((batch_size, dec_len or config.max_dec_len), jnp.int32)]
    if abstract:
        return tuple(jax.ShapeDtypeStruct(s, d) for s, d in shapes)
    return tuple(jnp.ones(s, d) for s, d in shapes)


def init_variables(model: EncoderDecoder, rng: jax.Array, batch_size: int = 1,
                   enc_len: int = 8, dec_len: int = 4) -> dict[str, Any]:
    """Initial variables ({'params', ['batch_stats']}). Wrap in jax.eval_shape for shapes only,
    or jax.jit(..., out_shardings=...) to create them sharded. Short dummy text lengths suffice:
    position tables are sized from the config, not from the dummy inputs."""
    c = model.config
    images, enc_tokens, dec_inputs = dummy_inputs(c, batch_size, enc_len, dec_len)
    return dict(model.init({"params": rng}, images, enc_tokens, dec_inputs, train=False))


def init_cache(model: EncoderDecoder, params: Any, enc_out: jnp.ndarray, enc_mask: jnp.ndarray,
               max_dec_len: int | None = None) -> Any:
    """Decoding cache for `make_tokens_to_logits`: one prefill call over a dummy [B, max_dec_len]
    input allocates the self-attention K/V and computes the cross-attention K/V from `enc_out`.

    Leaves: decoder/position (int32 scalar: next position, starts at 0), decoder/enc_mask [B,S],
    and per layer cached_key/cached_value [B, T|S, H, Dh] (with an extra layer axis at position 1
    when config.scan). All non-scalar leaves have the batch first.
    """
    max_dec_len = max_dec_len or model.config.max_dec_len
    dummy = jnp.zeros((enc_out.shape[0], max_dec_len), jnp.int32)
    _, variables = model.apply({"params": params}, dummy, enc_out, enc_mask, decode=True,
                               method=model.decode, mutable=["cache"])
    return variables["cache"]


def make_tokens_to_logits(model: EncoderDecoder, params: Any
                          ) -> Callable[[jnp.ndarray, Any, Any], tuple[jnp.ndarray, Any]]:
    """tokens_to_logits(ids [B,1], cache, step) -> (float32 logits [B,V], new cache).

    The position comes from the cache (`decoder/position`), so `step` is accepted for the
    decoding-loop interface but unused; feed token `step` at call number `step`.
    """

    def tokens_to_logits(ids: jnp.ndarray, cache: Any, step: Any = None
                         ) -> tuple[jnp.ndarray, Any]:
        del step
        logits, variables = model.apply({"params": params, "cache": cache}, ids, None, None,
                                        decode=True, method=model.decode, mutable=["cache"])
        return logits[:, -1], variables["cache"]

    return tokens_to_logits


def stack_layer_params(params: Any) -> Any:
    """Plain (config.scan=False) params -> scanned layout: layer_{i} subtrees stacked into
    `layers` with a leading layer axis (for checkpoint conversion and tests)."""
    out = dict(params)
    for part in ("encoder", "decoder"):
        sub = dict(out[part])
        names = sorted((k for k in sub if re.fullmatch(r"layer_\d+", k)), key=lambda k: int(k.rsplit("_", 1)[1]))
        if names:
            layers = [sub.pop(k) for k in names]
            sub["layers"] = jax.tree.map(lambda *xs: jnp.stack(xs), *layers)
        out[part] = sub
    return out
