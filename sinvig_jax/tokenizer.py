"""The project tokenizer: a SentencePiece text model plus 1000 location tokens, with fixed ids.

Id layout (the same for every model trained with `train_tokenizer`):

  0 <pad> | 1 <s> (BOS) | 2 </s> (EOS) | 3 <unk> | 4..1003 <bin_0>..<bin_999> | 1004.. text pieces

The bins are SentencePiece user-defined symbols, so they sit at fixed ids whatever the text vocabulary,
and the text "<bin_17>" encodes to exactly that token.

Boxes <-> bins (the grid, `check_box`, `BoxError`) live in `sinvig_jax.boxes` and the ids in
`sinvig_jax.constants`; both are re-exported here, where most callers look for them.
"""

from __future__ import annotations

import io
import itertools
import os
from collections.abc import Iterable, Sequence

import numpy as np

from sinvig_jax.boxes import BoxError, bins_to_box, box_to_bins, boxes_to_bins, check_box
from sinvig_jax.constants import (
    BIN_OFFSET,
    BIN_TOKENS,
    BOS_ID,
    BOX_LEN,
    EOS_ID,
    FIRST_TEXT_ID,
    NUM_BINS,
    PAD_ID,
    UNK_ID,
)
from sinvig_jax.tasks import template_sentences  # the prompt scaffolding must tokenize well

__all__ = [
    "BIN_OFFSET", "BIN_TOKENS", "BOS_ID", "BOX_LEN", "EOS_ID", "FIRST_TEXT_ID", "NUM_BINS", "PAD_ID", "UNK_ID",
    "BoxError", "Tokenizer", "bins_text", "bins_to_box", "box_to_bins", "box_to_token_ids", "boxes_to_bins",
    "check_box", "is_bin_id", "token_ids_to_box",
]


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
