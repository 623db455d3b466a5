"""Image decoding and preprocessing, the same for training, evaluation and the agent.

An image becomes float32 [size, size, 3] in [-1, 1], warped to a square (aspect not kept), bilinear,
as TiO does. JPEGs decode at a reduced scale >= size first (PIL's draft mode).
"""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from data_pipelines import records as rec_lib


def _to_array(img: Image.Image, size: int) -> np.ndarray:
    img.draft("RGB", (size, size))  # JPEG: decode at a reduced scale >= size (no-op otherwise)
    if img.mode != "RGB":
        img = img.convert("RGB")
    if img.size != (size, size):
        img = img.resize((size, size), Image.BILINEAR)
    arr = np.asarray(img, np.float32)
    arr *= 2.0 / 255.0
    arr -= 1.0
    return arr


def preprocess_image(image: bytes | Image.Image, size: int) -> np.ndarray:
    """PNG/JPEG bytes or a PIL image -> float32 [size, size, 3] in [-1, 1], warped to a square."""
    if not isinstance(image, Image.Image):
        image = Image.open(io.BytesIO(image))
    return _to_array(image, size)


def record_image(record: rec_lib.Record, size: int) -> np.ndarray:
    """A record's image as `preprocess_image` gives it; raises
    InvalidRecordError naming the record when the bytes do not decode or the size is not the record's."""
    try:
        img = Image.open(io.BytesIO(record.image))
        if img.size != (record.width, record.height):
            raise rec_lib.InvalidRecordError(f"record {record.name}: image is {img.size[0]}x{img.size[1]} "
                                             f"but record says {record.width}x{record.height}")
        return _to_array(img, size)
    except rec_lib.InvalidRecordError:
        raise
    except Exception as e:  # PIL raises many types for truncated / garbage bytes
        raise rec_lib.InvalidRecordError(f"record {record.name}: image does not decode ({e})") from e
