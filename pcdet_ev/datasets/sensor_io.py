"""File readers every dataset loader shares (Ev-Waymo, DSEC-3DOD): a sensor file in, an array
out, and a FileNotFoundError / ValueError naming the file when it is missing or unreadable.

    load_npy   a `.npy` array, no pickles
    read_png   an image file (8-bit RGB / grey, 16-bit grey) -> (3, H, W) float32 RGB in [0, 1]
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .events import NPY_LOAD_ERRORS

__all__ = ["load_npy", "read_png"]


def load_npy(path: Path, what: str) -> np.ndarray:
    """The array of a `.npy` file (any shape and dtype; `what` names it in errors)."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: {what} not found")
    try:
        # allow_pickle=False: a data file must never run code when it is read
        return np.load(path, allow_pickle=False)
    except NPY_LOAD_ERRORS as err:
        raise ValueError(f"{path}: cannot read {what} (truncated or corrupt?): {err}") from None


def read_png(path: Path) -> np.ndarray:
    """An image file -> (3, H, W) float32 RGB in [0, 1] (Pillow; FileNotFoundError / ValueError
    naming the file)."""
    try:
        from PIL import Image
    except ImportError as err:  # pragma: no cover - Pillow ships with matplotlib
        raise ImportError("reading image_0/*.png needs Pillow: pip install pillow") from err
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: image not found")
    try:
        with Image.open(path) as img:
            if img.mode in ("I;16", "I;16B", "I;16L", "I"):
                # 16-bit grey: Pillow's convert("RGB") would clip it to 8 bits (0..255 -> white)
                grey = np.asarray(img, dtype=np.float32) / np.float32(65535.0)
                if grey.size and (grey.min() < 0 or grey.max() > 1):
                    raise ValueError(f"mode {img.mode}: values outside 16 bits")
                return np.ascontiguousarray(np.broadcast_to(grey, (3,) + grey.shape))
            if img.mode not in ("1", "L", "LA", "P", "RGB", "RGBA", "RGBX", "CMYK", "YCbCr"):
                raise ValueError(f"image mode {img.mode!r} is not an 8/16-bit RGB or grey image")
            arr = np.asarray(img.convert("RGB"))
    except (OSError, ValueError, SyntaxError) as err:
        raise ValueError(f"{path}: cannot read the image (truncated or corrupt?): {err}") from None
    return np.ascontiguousarray(arr.transpose(2, 0, 1), dtype=np.float32) / np.float32(255.0)
