"""Reading photographs as the networks take them: (H,W,3) uint8 RGB.

OpenCV decodes to BGR; every reader of the runtime goes through `read_rgb`, so the channel order is
converted in one place. Grayscale photos (8- or 16-bit) are converted to RGB by replicating the
gray channel, 16-bit values are scaled to 8 bits (v / 257), an alpha channel is dropped; the
conversion is reported, never silent.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .errors import SixdError


def to_rgb8(img: np.ndarray) -> tuple[np.ndarray, str | None]:
    """A decoded OpenCV image (H,W[,C]) uint8/uint16, BGR(A) or gray -> ((H,W,3) uint8 RGB, what was
    converted or None)."""
    notes = []
    if img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
        notes.append("16-bit scaled to 8-bit")
    elif img.dtype != np.uint8:
        raise SixdError(f"unsupported pixel type {img.dtype}: give an 8- or 16-bit image")
    if img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 1):
        img = cv2.cvtColor(img.reshape(img.shape[:2]), cv2.COLOR_GRAY2RGB)
        notes.append("grayscale replicated to RGB (the networks were trained on colour; expect lower accuracy)")
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
        notes.append("alpha channel dropped")
    elif img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    else:
        raise SixdError(f"unsupported image shape {img.shape}: give a colour or grayscale image")
    return np.ascontiguousarray(img), ("; ".join(notes) or None)


def imread(path: str | Path, what: str = "image") -> np.ndarray:
    """An image file as OpenCV decodes it (IMREAD_UNCHANGED); a SixdError naming `what` when it is
    missing or not an image OpenCV can decode."""
    path = Path(path)
    if not path.is_file():
        raise SixdError(f"{what} {path} not found")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.size == 0:
        raise SixdError(f"cannot read {what} {path}: not an image file OpenCV can decode")
    return raw


def read_rgb(path: str | Path, with_note: bool = False):
    """(H,W,3) uint8 RGB of an image file [and the conversion note]; a SixdError when it is missing or
    not an image OpenCV can decode."""
    rgb, note = to_rgb8(imread(path))
    return (rgb, note) if with_note else rgb


def read_mask(path: str | Path, size: tuple[int, int]) -> np.ndarray:
    """(H,W) bool of a mask image file (any pixel above 0 is the object); size (W, H) px, the photo's.
    A SixdError when it is missing, unreadable, of another size or empty."""
    raw = imread(path, "mask")
    if (raw.shape[1], raw.shape[0]) != tuple(size):
        raise SixdError(f"mask {path} is {raw.shape[1]}x{raw.shape[0]} px but the image is {size[0]}x{size[1]}: "
                        "give the mask of this image")
    m = (raw.reshape(raw.shape[0], raw.shape[1], -1) > 0).any(-1)
    if not m.any():
        raise SixdError(f"mask {path} is empty (no pixel above 0): give the object's visible pixels, or leave out --mask")
    return m
