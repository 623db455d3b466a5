"""The project tokenizer: a SentencePiece text model plus 1000 location tokens, with fixed ids.

Id layout (the same for every model trained with `train_tokenizer`):

  0 <pad> | 1 <s> (BOS) | 2 </s> (EOS) | 3 <unk> | 4..1003 <bin_0>..<bin_999> | 1004.. text pieces

The bins are SentencePiece user-defined symbols, so they sit at fixed ids whatever the text vocabulary,
and the text "<bin_17>" encodes to exactly that token.

Boxes <-> tokens (REFERENCE.md): a pixel xyxy box is divided by the ORIGINAL image size (w, h, w, h),
clipped to [0.001, 0.999] and each coordinate becomes bin round(v * 999), order x0 y0 x1 y1. The inverse
is v = bin / 999 (TiO divided by 1000; we decode with the exact inverse of what we encode).

Clip policy for boxes: coordinates may lie up to `tolerance` pixels (default 1) outside the image
(annotation rounding) and are clipped; anything further out, non-finite values and degenerate boxes
(x1 <= x0 or y1 <= y0) raise `BoxError`.
"""

from __future__ import annotations

import io
import itertools
import os
from collections.abc import Iterable, Sequence

import numpy as np

PAD_ID, BOS_ID, EOS_ID, UNK_ID = 0, 1, 2, 3
BIN_OFFSET = 4
NUM_BINS = 1000
FIRST_TEXT_ID = BIN_OFFSET + NUM_BINS
BIN_TOKENS = tuple(f"<bin_{i}>" for i in range(NUM_BINS))
_LO, _HI = 0.001, 0.999


class BoxError(ValueError):
    """A box that cannot be turned into location tokens."""


def check_box(box: Sequence[float], width: float, height: float, *, tolerance: float = 1.0) -> np.ndarray:
    """Returns the box as float64 clipped to the image, or raises BoxError saying what is wrong."""
    b = np.asarray(box, np.float64)
    if b.shape != (4,):
        raise BoxError(f"box must have 4 coordinates x0 y0 x1 y1, got shape {b.shape}")
    if not (np.isfinite(width) and np.isfinite(height)) or width <= 0 or height <= 0:
        raise BoxError(f"invalid image size {width}x{height}")
    if not np.all(np.isfinite(b)):
        raise BoxError(f"box {b.tolist()} has non-finite coordinates")
    x0, y0, x1, y1 = b
    if x1 <= x0 or y1 <= y0:
        raise BoxError(f"degenerate box {b.tolist()}: needs x1 > x0 and y1 > y0")
    if x0 < -tolerance or y0 < -tolerance or x1 > width + tolerance or y1 > height + tolerance:
        raise BoxError(f"box {b.tolist()} lies outside the {width:g}x{height:g} image")
    return np.clip(b, 0.0, [width, height, width, height])


def box_to_bins(box: Sequence[float], width: float, height: float, *, tolerance: float = 1.0) -> np.ndarray:
    """Pixel xyxy box of a `width` x `height` image -> int32[4] bin indices in [0, 999]."""
    b = np.asarray(box, np.float64)
    if b.shape != (4,):
        raise BoxError(f"box must have 4 coordinates x0 y0 x1 y1, got shape {b.shape}")
    return boxes_to_bins(b[None], width, height, tolerance=tolerance)[0]


def boxes_to_bins(boxes: Sequence[Sequence[float]] | np.ndarray, width: float, height: float, *,
                  tolerance: float = 1.0) -> np.ndarray:
    """Pixel xyxy boxes float [N, 4] of a `width` x `height` image -> int32 [N, 4] bin indices in
    [0, 999], all at once; a bad row raises the BoxError `check_box` gives it (the first such row)."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    if not (np.isfinite(width) and np.isfinite(height)) or width <= 0 or height <= 0:
        raise BoxError(f"invalid image size {width}x{height}")
    with np.errstate(invalid="ignore"):
        ok = (np.isfinite(b).all(-1) & (b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])
              & (b[:, :2] >= -tolerance).all(-1) & (b[:, 2] <= width + tolerance) & (b[:, 3] <= height + tolerance))
    if not ok.all():
        check_box(b[int(np.argmin(ok))], width, height, tolerance=tolerance)  # raises, naming the problem
    scale = np.array([width, height, width, height])
    v = np.clip(np.clip(b, 0.0, scale) / scale, _LO, _HI)
    return np.round(v * (NUM_BINS - 1)).astype(np.int32)


def bins_to_box(bins: Sequence[int], width: float, height: float) -> np.ndarray:
    """Exact inverse of `box_to_bins` up to quantisation: int[4] bins -> float32 pixel xyxy box."""
    q = np.asarray(bins)
    if q.shape[-1] != 4 or np.any(q < 0) or np.any(q >= NUM_BINS):
        raise BoxError(f"bins {np.asarray(bins).tolist()} are not 4 values in [0, {NUM_BINS})")
    scale = np.array([width, height, width, height], np.float64)
    return (q / (NUM_BINS - 1) * scale).astype(np.float32)


def box_to_token_ids(box: Sequence[float], width: float, height: float, **kw) -> list[int]:
    return (box_to_bins(box, width, height, **kw) + BIN_OFFSET).tolist()


def token_ids_to_box(ids: Sequence[int], width: float, height: float) -> np.ndarray:
    ids = np.asarray(ids)
    if ids.shape != (4,) or np.any(ids < BIN_OFFSET) or np.any(ids >= FIRST_TEXT_ID):
        raise BoxError(f"token ids {ids.tolist()} are not 4 location tokens")
    return bins_to_box(ids - BIN_OFFSET, width, height)


def is_bin_id(ids) -> np.ndarray:
    ids = np.asarray(ids)
    return (ids >= BIN_OFFSET) & (ids < FIRST_TEXT_ID)


def bins_text(bins: Sequence[int]) -> str:
    """The 4 bins as text (no separators), as the Oracle's '#region:' field shows them."""
    return "".join(BIN_TOKENS[int(b)] for b in bins)


class Tokenizer:
    """SentencePiece model with the fixed special/bin id layout above. Text is lowercased."""

    def __init__(self, model_proto: bytes, path: str | None = None):
        import sentencepiece as spm

        self.path = path
        self.proto = model_proto
        self.sp = spm.SentencePieceProcessor(model_proto=model_proto)
        got = {i: self.sp.id_to_piece(i) for i in (PAD_ID, BOS_ID, EOS_ID, UNK_ID, BIN_OFFSET, FIRST_TEXT_ID - 1)}
        want = {PAD_ID: "<pad>", BOS_ID: "<s>", EOS_ID: "</s>", UNK_ID: "<unk>",
                BIN_OFFSET: BIN_TOKENS[0], FIRST_TEXT_ID - 1: BIN_TOKENS[-1]}
        if got != want:
            raise ValueError(f"tokenizer {path or ''} does not have the project's id layout: {got} != {want}")

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | os.PathLike) -> Tokenizer:
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"tokenizer model {path!r} does not exist (train one with "
                                    f"`python -m sinvig_jax.tokenizer --corpus FILE --out {path}`)")
        with open(path, "rb") as f:
            return cls(f.read(), path)

    @classmethod
    def train(cls, sentences: Iterable[str], out_path: str | os.PathLike, *, vocab_size: int = 2048,
              model_type: str = "bpe", character_coverage: float = 1.0) -> Tokenizer:
        """Trains a text model on `sentences` and writes it atomically to `out_path`."""
        import sentencepiece as spm

        from sinvig_jax.prompts import template_sentences  # the prompt scaffolding must tokenize well

        if vocab_size <= FIRST_TEXT_ID + 16:
            raise ValueError(f"vocab_size {vocab_size} leaves no room for text after {FIRST_TEXT_ID} fixed ids")
        lines = itertools.chain(template_sentences(), sentences)
        buf = io.BytesIO()
        spm.SentencePieceTrainer.train(
            sentence_iterator=(s.strip().lower() for s in lines if s.strip()),
            model_writer=buf,
            vocab_size=vocab_size,
            hard_vocab_limit=False,  # small corpora (the tabletop world) have fewer pieces than asked
            model_type=model_type,
            character_coverage=character_coverage,
            pad_id=PAD_ID, bos_id=BOS_ID, eos_id=EOS_ID, unk_id=UNK_ID,
            user_defined_symbols=list(BIN_TOKENS) + ["\n"],  # prompt line breaks
            split_digits=True,
            normalization_rule_name="identity",  # keep '\n', '#', quotes of the prompt format verbatim
            remove_extra_whitespaces=False,
            byte_fallback=False,
            minloglevel=2,
        )
        out_path = os.fspath(out_path)
        os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
        tmp = f"{out_path}.tmp-{os.getpid()}"
        with open(tmp, "wb") as f:
            f.write(buf.getvalue())
        os.replace(tmp, out_path)
        return cls(buf.getvalue(), out_path)

    # -- use ------------------------------------------------------------------------------------
    @property
    def vocab_size(self) -> int:
        return self.sp.get_piece_size()

    def encode(self, text: str) -> list[int]:
        return self.sp.encode(text.lower())

    def decode(self, ids: Iterable[int]) -> str:
        """Text of ids up to the first EOS; pad/BOS dropped, bins rendered as <bin_i>."""
        out = []
        for i in ids:
            i = int(i)
            if i == EOS_ID:
                break
            if i in (PAD_ID, BOS_ID):
                continue
            out.append(i)
        return self.sp.decode(out)

    def _single(self, word: str) -> int:
        ids = self.encode(word)
        if len(ids) != 1:
            raise ValueError(f"{word!r} is not a single token in this tokenizer ({ids}); the stop predictor needs it")
        return ids[0]

    @property
    def yes_id(self) -> int:
        return self._single("yes")

    @property
    def no_id(self) -> int:
        return self._single("no")


def main(argv: Sequence[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m sinvig_jax.tokenizer",
                                description="Train the project tokenizer (text pieces + 1000 location tokens).")
    p.add_argument("--corpus", required=True, nargs="+", help="text files, one sentence per line")
    p.add_argument("--out", required=True, help="path of the .model file to write")
    p.add_argument("--vocab_size", type=int, default=2048, help="total ids incl. 4 specials and 1000 bins")
    p.add_argument("--model_type", default="bpe", choices=["bpe", "unigram"],
                   help="bpe (default); unigram was measured to split common words into characters "
                        "beside the 1000 bin symbols")
    a = p.parse_args(argv)

    def lines():
        for path in a.corpus:
            with open(path) as f:
                yield from f

    tok = Tokenizer.train(lines(), a.out, vocab_size=a.vocab_size, model_type=a.model_type)
    print(f"wrote {a.out}: {tok.vocab_size} ids ({tok.vocab_size - FIRST_TEXT_ID} text pieces)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
