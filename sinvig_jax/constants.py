"""Numbers the whole stack agrees on, in one place: the fixed token ids and the location-bin grid.

Pure Python (no JAX, no numpy), so the tokenizer, the model, the decoders and the input pipeline all
import these instead of keeping copies. Id layout (docs/DESIGN.md):

  0 <pad> | 1 <s> (BOS) | 2 </s> (EOS) | 3 <unk> | 4..1003 <bin_0>..<bin_999> | 1004.. text pieces
"""

PAD_ID, BOS_ID, EOS_ID, UNK_ID = 0, 1, 2, 3
BIN_OFFSET = 4  # id of <bin_0>
NUM_BINS = 1000  # location bins per coordinate
FIRST_TEXT_ID = BIN_OFFSET + NUM_BINS
BIN_TOKENS = tuple(f"<bin_{i}>" for i in range(NUM_BINS))
BOX_LEN = 4  # a box is four location tokens, x0 y0 x1 y1
BIN_CLIP = (0.001, 0.999)  # normalised coordinates are clipped to this range before binning

RELATION_RANKS = 4  # ranks told apart by the relation head: 1st, 2nd, 3rd, 4th or later
