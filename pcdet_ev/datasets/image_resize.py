"""Image and event-grid resizing shared by the loaders (IMAGE_SCALE, EVENT_SCALE): numpy, with
the semantics of the official loaders' cv2.resize (bilinear) and F.interpolate (nearest)."""

from __future__ import annotations

from typing import Tuple

import numpy as np

__all__ = ["positive_scale", "resize_bilinear", "resize_nearest", "scaled_shape"]


def positive_scale(value: object, key: str) -> float:
    """A config scale (IMAGE_SCALE, EVENT_SCALE, ...) as a positive float; ValueError naming
    the key otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{key}: expected a positive number, got {value!r}")
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{key}: expected a positive number, got {value}")
    return float(value)


def scaled_shape(height: int, width: int, scale: float) -> tuple:
    """(H, W) of an image resized by `scale` (int() as the official loaders)."""
    return int(height * scale), int(width * scale)


def _axis_weights(n_in: int, n_out: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    # cv2 INTER_LINEAR: source coordinate (dst + 0.5) * in / out - 0.5, clamped to the edges.
    src = (np.arange(n_out, dtype=np.float64) + 0.5) * (n_in / n_out) - 0.5
    src = np.clip(src, 0.0, n_in - 1)
    i0 = np.floor(src).astype(np.int64)
    i1 = np.minimum(i0 + 1, n_in - 1)
    return i0, i1, src - i0


def resize_bilinear(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """image (C, H, W) float32 -> (C, height, width) float32, bilinear with half-pixel centres
    (cv2.resize INTER_LINEAR semantics, no anti-aliasing)."""
    c, h, w = image.shape
    if (h, w) == (height, width):
        return image
    r0, r1, wr = _axis_weights(h, height)
    c0, c1, wc = _axis_weights(w, width)
    img = image.astype(np.float64)
    rows = img[:, r0] * (1 - wr)[None, :, None] + img[:, r1] * wr[None, :, None]
    out = rows[:, :, c0] * (1 - wc) + rows[:, :, c1] * wc
    return np.ascontiguousarray(out, dtype=np.float32)


def resize_nearest(grids: np.ndarray, height: int, width: int) -> np.ndarray:
    """grids (..., H, W) -> (..., height, width), nearest with source index floor(dst * in / out)
    (torch F.interpolate mode 'nearest')."""
    h, w = grids.shape[-2:]
    if (h, w) == (height, width):
        return grids
    rows = (np.arange(height) * h) // height
    cols = (np.arange(width) * w) // width
    return np.ascontiguousarray(grids[..., rows[:, None], cols[None, :]])
