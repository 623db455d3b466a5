"""A file's content fingerprint, cheap at any size: what a resumed run, self-play and polishing check
their input files against (a regenerated file of the same size is told apart from a byte-identical one)."""

from __future__ import annotations

import hashlib
import os

FINGERPRINT_BLOCK = 1 << 16  # bytes per sampled block
FINGERPRINT_BLOCKS = 32  # blocks: the first, the last and evenly spaced ones between


def file_fingerprint(path: str) -> str:
    """sha256 (hex) of the file's size and of FINGERPRINT_BLOCKS blocks of FINGERPRINT_BLOCK bytes
    spread over it, first and last included (the whole file when it is that small): 2 MiB read per
    file at any size, so a regenerated split of the same size but other records is told apart from a
    byte-identical rewrite without hashing gigabytes at every start."""
    size = os.path.getsize(path)
    h = hashlib.sha256(str(size).encode())
    with open(path, "rb") as f:
        if size <= FINGERPRINT_BLOCK * FINGERPRINT_BLOCKS:
            h.update(f.read())
        else:
            last = size - FINGERPRINT_BLOCK
            for i in range(FINGERPRINT_BLOCKS):
                f.seek(last * i // (FINGERPRINT_BLOCKS - 1))
                h.update(f.read(FINGERPRINT_BLOCK))
    return h.hexdigest()
