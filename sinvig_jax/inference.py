"""Batched model calls for every role: encode once, then cached decoding of text or a box, the stop
decision, and sequence scoring. Everything above (agent, self-play, evaluation, the trainer's val
Guesser metric) calls these; each is jitted once per input shape and decoding option.

- `generate(variables, images, enc_tokens, kind=..., beam_size=..., max_len=...)`: tokens [B, max_len]
  (EOS-terminated, PAD after) and scores [B]; kind 'text' forbids location tokens, 'box' forces exactly
  four location tokens then EOS.
- `stop_prob(variables, images, enc_tokens)`: p(yes) of the stop predictor from one decoder step,
  comparing only the 'yes' and 'no' logits.
- `sequence_logprob(...)`: length-normalised log-likelihood of given target sequences (multi-choice
  ranking in evaluation).

`images` is either pixels (float32 [B, S, S, 3]) or the `ImageFeatures` of `image_features(variables,
pixels)`: the ResNet half of the encoder, computed once per image and reused by every role call on it
(a self-play game asks four roles about one image every turn). Both give the same outputs; each form
compiles separately.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from sinvig_jax import decoding
from sinvig_jax import tokenizer as tk
from sinvig_jax.models.encdec import init_cache, make_tokens_to_logits


def _params(variables: dict) -> Any:
    return variables["params"]


@flax.struct.dataclass
class ImageFeatures:
    """ResNet features [B, h, w, C] of a batch of images under one model's weights, on the device.

    Pass it in place of the pixels to any RoleModel call; only valid with the weights it was computed
    with. `take` selects rows on the device (the images of the games still running)."""

    feats: jax.Array

    def __len__(self) -> int:
        return self.feats.shape[0]

    def take(self, rows: Sequence[int] | np.ndarray) -> ImageFeatures:
        """The features of `rows` (any order, repeats allowed); all rows in order is `self`, no copy."""
        rows = np.asarray(rows, np.int32)
        if len(rows) == len(self) and np.array_equal(rows, np.arange(len(self))):
            return self
        return ImageFeatures(self.feats[jnp.asarray(rows)])

    @staticmethod
    def concatenate(parts: Sequence[ImageFeatures]) -> ImageFeatures:
        return parts[0] if len(parts) == 1 else ImageFeatures(jnp.concatenate([p.feats for p in parts]))


Images = jax.Array | ImageFeatures  # pixels float32 [B, S, S, 3] in [-1, 1], or their features


class RoleModel:
    """Jitted, batched role calls for one model definition (weights are passed per call)."""

    def __init__(self, model, *, yes_id: int | None = None, no_id: int | None = None,
                 text_vocab_size: int | None = None):
        self.model = model
        self.yes_id, self.no_id = yes_id, no_id
        # The model's vocab may be padded beyond the tokenizer's; text decoding never emits those ids.
        self.text_vocab_size = text_vocab_size

    @functools.partial(jax.jit, static_argnums=0)
    def image_features(self, variables, images: jax.Array) -> ImageFeatures:
        """The ResNet half of `encode` (inference mode, as in `encode`: BatchNorm uses its running stats)."""
        return ImageFeatures(self.model.apply(variables, images, train=False, method=self.model.image_features))

    def _encode(self, variables, images: Images, enc_tokens):
        if isinstance(images, ImageFeatures):
            return self.model.apply(variables, images.feats, enc_tokens, train=False,
                                    method=self.model.encode_features)
        return self.model.apply(variables, images, enc_tokens, train=False, method=self.model.encode)

    @functools.partial(jax.jit, static_argnums=0)
    def encode(self, variables, images: Images, enc_tokens):
        return self._encode(variables, images, enc_tokens)

    @functools.partial(jax.jit, static_argnums=0, static_argnames=("kind", "beam_size", "max_len", "length_penalty"))
    def generate(self, variables, images: Images, enc_tokens, *, kind: str = "text", beam_size: int = 1,
                 max_len: int = 24, length_penalty: float = 0.6):
        if kind not in ("text", "box"):
            raise ValueError(f"kind must be 'text' or 'box', got {kind!r}")
        if kind == "box":
            max_len = decoding.BOX_LEN + 1
        enc_out, enc_mask = self._encode(variables, images, enc_tokens)
        params = _params(variables)
        # The cache needs room for BOS plus max_len outputs.
        cache = init_cache(self.model, params, enc_out, enc_mask, max_dec_len=max_len + 1)
        fn = make_tokens_to_logits(self.model, params)
        mask = decoding.box_constraint() if kind == "box" else decoding.text_constraint()
        if kind == "text" and self.text_vocab_size is not None:
            mask = decoding.compose_constraints(mask, _ids_below(self.text_vocab_size))
        batch = enc_tokens.shape[0]
        if beam_size == 1:
            out = decoding.greedy(fn, cache, batch_size=batch, max_len=max_len, logit_mask_fn=mask)
            return out.tokens, out.logprobs / jnp.maximum(out.lengths, 1)
        tokens, scores = decoding.beam_search(fn, cache, batch_size=batch, beam_size=beam_size, max_len=max_len,
                                              length_penalty=length_penalty, logit_mask_fn=mask,
                                              beam_invariant=encoder_side_cache)
        return tokens[:, 0], scores[:, 0]

    @functools.partial(jax.jit, static_argnums=0)
    def first_logits(self, variables, images: Images, enc_tokens):
        """Decoder logits at the first position (after BOS): [B, V]."""
        bos = jnp.full((enc_tokens.shape[0], 1), tk.BOS_ID, jnp.int32)
        return self._decode(variables, images, enc_tokens, bos)[:, 0]

    def _decode(self, variables, images: Images, enc_tokens, dec_inputs):
        """The full forward pass (teacher forcing): float32 logits [B, T, V]."""
        enc_out, enc_mask = self._encode(variables, images, enc_tokens)
        return self.model.apply(variables, dec_inputs, enc_out, enc_mask, train=False, method=self.model.decode)

    def stop_prob(self, variables, images: Images, enc_tokens) -> jax.Array:
        """p("yes, it is clear") per row: float32 [B], one jitted call (the {yes, no} softmax inside it:
        run eagerly, its slices and sigmoid were five dispatches of a few rows each)."""
        if self.yes_id is None:
            raise ValueError("RoleModel needs yes_id/no_id for the stop predictor")
        return self._stop_prob(variables, images, enc_tokens)

    @functools.partial(jax.jit, static_argnums=0)
    def _stop_prob(self, variables, images: Images, enc_tokens) -> jax.Array:
        logits = self.first_logits(variables, images, enc_tokens)
        return decoding.yes_no_decision(logits, self.yes_id, self.no_id)[1]

    @functools.partial(jax.jit, static_argnums=0)
    def sequence_logprob(self, variables, images: Images, enc_tokens, dec_inputs, dec_targets):
        """Length-normalised log p(dec_targets | inputs) per row: float32 [B]."""
        logits = self._decode(variables, images, enc_tokens, dec_inputs)
        logp = jax.nn.log_softmax(logits.astype(jnp.float32), -1)
        tok = jnp.take_along_axis(logp, dec_targets[..., None], -1)[..., 0]
        w = (dec_targets > 0).astype(jnp.float32)
        return (tok * w).sum(-1) / jnp.maximum(w.sum(-1), 1.0)


def encoder_side_cache(path: str) -> bool:
    """Decoder cache leaves computed once from the encoder (`init_cache`): the cross-attention K/V
    and the encoder mask. Every beam of a query holds the same rows, so beam search need not
    re-gather them (`decoding.beam_search(beam_invariant=...)`)."""
    return "['cross_attn']" in path or path.endswith("['enc_mask']")


def _ids_below(n: int) -> decoding.LogitMaskFn:
    def mask_fn(step, tokens, vocab_size):
        return jnp.where(jnp.arange(vocab_size) < n, 0.0, decoding.NEG_INF)[None, :]

    return mask_fn


def box_tokens_to_pixels(tokens: np.ndarray, image_size: np.ndarray) -> np.ndarray:
    """[B, >=4] location-token ids (from 'box' generation) + [B, 2] original (w, h) -> [B, 4] pixel
    xyxy. Coordinates are ordered (x0 <= x1, y0 <= y1) since the model may emit them swapped."""
    bins = np.clip(np.asarray(tokens)[:, :4] - tk.BIN_OFFSET, 0, tk.NUM_BINS - 1)
    wh = np.asarray(image_size, np.float64)
    scale = np.concatenate([wh, wh], -1)
    box = bins / (tk.NUM_BINS - 1) * scale
    x0, x1 = np.minimum(box[:, 0], box[:, 2]), np.maximum(box[:, 0], box[:, 2])
    y0, y1 = np.minimum(box[:, 1], box[:, 3]), np.maximum(box[:, 1], box[:, 3])
    return np.stack([x0, y0, x1, y1], -1).astype(np.float32)


def make_grounder(model):
    """fn(variables, batch) -> [B, 4] pixel boxes by greedy constrained decoding (the val Guesser metric).

    `batch` holds 'image', 'enc_tokens' and 'image_size' (original w, h)."""
    roles = RoleModel(model)

    def ground(variables, batch):
        tokens, _ = roles.generate(variables, batch["image"], batch["enc_tokens"], kind="box")
        return box_tokens_to_pixels(np.asarray(tokens), np.asarray(batch["image_size"]))

    return ground
