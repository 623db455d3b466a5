"""Box geometry on host arrays (numpy only): the pixel box <-> location-bin grid, and IoU.

Boxes <-> bins (REFERENCE.md): a pixel xyxy box is divided by the ORIGINAL image size (w, h, w, h),
clipped to [0.001, 0.999] and each coordinate becomes bin round(v * 999), order x0 y0 x1 y1. The inverse
is v = bin / 999 (TiO divided by 1000; we decode with the exact inverse of what we encode).

Clip policy for boxes: coordinates may lie up to `tolerance` pixels (default 1) outside the image
(annotation rounding) and are clipped; anything further out, non-finite values and degenerate boxes
(x1 <= x0 or y1 <= y0) raise `BoxError`.

`box_iou` and the grounding success live here, not in `sinvig_jax.metrics` (which wraps the Java text
metrics), so the trainer, the self-play engine and the polisher score boxes without that module.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sinvig_jax.constants import BIN_CLIP, NUM_BINS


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
    v = np.clip(np.clip(b, 0.0, scale) / scale, *BIN_CLIP)
    return np.round(v * (NUM_BINS - 1)).astype(np.int32)


def bins_to_box(bins: Sequence[int], width: float, height: float) -> np.ndarray:
    """Exact inverse of `box_to_bins` up to quantisation: int[4] bins -> float32 pixel xyxy box."""
    q = np.asarray(bins)
    if q.shape[-1] != 4 or np.any(q < 0) or np.any(q >= NUM_BINS):
        raise BoxError(f"bins {np.asarray(bins).tolist()} are not 4 values in [0, {NUM_BINS})")
    scale = np.array([width, height, width, height], np.float64)
    return (q / (NUM_BINS - 1) * scale).astype(np.float32)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection over union of xyxy boxes, broadcast over leading dims: [..., 4] x [..., 4] -> [...].

    Degenerate cases are 0, never NaN: disjoint or edge-touching boxes, zero-area (or inverted,
    x2 < x1) boxes, and boxes with a non-finite coordinate (e.g. a prediction that failed to parse).
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape[-1:] != (4,) or b.shape[-1:] != (4,):
        raise ValueError(f"boxes must have a last dim of 4 (x1, y1, x2, y2), got {a.shape} and {b.shape}")

    def area(box):
        return np.clip(box[..., 2] - box[..., 0], 0, None) * np.clip(box[..., 3] - box[..., 1], 0, None)

    with np.errstate(invalid="ignore"):
        inter_w = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
        inter_h = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
        inter = inter_w * inter_h
        union = area(a) + area(b) - inter
        iou = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    return np.where(np.isfinite(iou), iou, 0.0)


def grounding_success(pred: np.ndarray, target: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """Guesser success per box: IoU strictly greater than `threshold` (InViG: 0.5)."""
    return box_iou(pred, target) > threshold


def mean_iou(pred: np.ndarray, target: np.ndarray) -> float:
    """Mean IoU over all boxes (failed / non-finite predictions count as 0)."""
    iou = box_iou(pred, target)
    if iou.size == 0:
        raise ValueError("no boxes")
    return float(np.mean(iou))
