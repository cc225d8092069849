"""ROI crop by bounding box and the exact inverse map.

An ROI is a square window of side S image px centred at (cx, cy), resized to R x R px:
u_roi = (u - cx) * R / S + (R - 1) / 2 (same for v; OpenCV pixel-centre convention, so the
window's outer edges cx -+ S/2 map to the ROI's outer pixel edges -0.5 and R - 0.5).
Normalised ROI coordinates are n = (u_roi + 0.5) / R * 2 - 1 = 2 (u - cx) / S, in [-1, 1].
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .errors import SixdError


@dataclass(frozen=True)
class Roi:
    """Square ROI window: centre (cx, cy) px, side S px in the image; R px in the network."""

    cx: float
    cy: float
    side: float
    size: int

    @property
    def scale(self) -> float:
        """ROI px per image px."""
        return self.size / self.side

    def affine(self) -> np.ndarray:
        """(2,3) float64 map image px -> ROI px, for cv2.warpAffine."""
        s, c = self.scale, (self.size - 1) / 2
        return np.array([[s, 0.0, c - s * self.cx], [0.0, s, c - s * self.cy]])

    def image_to_roi(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) image px -> (..., 2) ROI px."""
        return (np.asarray(uv, dtype=np.float64) - (self.cx, self.cy)) * self.scale + (self.size - 1) / 2

    def roi_to_image(self, uv_roi: np.ndarray) -> np.ndarray:
        """(..., 2) ROI px -> (..., 2) image px (exact inverse of image_to_roi)."""
        return (np.asarray(uv_roi, dtype=np.float64) - (self.size - 1) / 2) / self.scale + (self.cx, self.cy)

    def image_to_norm(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) image px -> (..., 2) normalised ROI coords in [-1, 1] over the ROI."""
        return (self.image_to_roi(uv) + 0.5) / self.size * 2.0 - 1.0

    def norm_to_image(self, n: np.ndarray) -> np.ndarray:
        """(..., 2) normalised ROI coords -> (..., 2) image px."""
        return self.roi_to_image((np.asarray(n, dtype=np.float64) + 1.0) / 2.0 * self.size - 0.5)

    def crop(self, image: np.ndarray) -> np.ndarray:
        """(H,W,C) uint8 image -> (R,R,C) ROI, bilinear, zeros outside the image. When the window
        shrinks (S > R), the window's pixels are first low-pass filtered with a Gaussian of
        sigma = (S / R - 1) / 2 image px (scikit-image's anti-aliasing rule), so that detail finer
        than an ROI pixel does not alias; the geometry is exactly that of `affine`."""
        A = self.affine()
        shrink = self.side / self.size
        if shrink > 1.0:
            sigma = (shrink - 1.0) / 2.0
            m = int(np.ceil(3 * sigma)) + 2                     # kernel reach + bilinear support
            H, W = image.shape[:2]
            h = self.side / 2
            x0, y0 = max(int(np.floor(self.cx - h)) - m, 0), max(int(np.floor(self.cy - h)) - m, 0)
            x1, y1 = min(int(np.ceil(self.cx + h)) + m + 1, W), min(int(np.ceil(self.cy + h)) + m + 1, H)
            if x1 <= x0 or y1 <= y0:                            # window entirely outside the image
                return np.zeros((self.size, self.size) + image.shape[2:], image.dtype)
            image = cv2.GaussianBlur(image[y0:y1, x0:x1], (0, 0), sigma)
            A = A.copy()
            A[:, 2] += A[:, :2] @ (x0, y0)                      # region px -> ROI px
        return cv2.warpAffine(image, A, (self.size, self.size), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def paste_grid(roi: Roi, values: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(g,g) float values on a g x g grid over roi's window (cell centres as for a g-px ROI: the
    heatmaps' grid for g = R/4) -> (H,W) float32 image of them, bilinear, 0 outside the window."""
    g = int(values.shape[0])
    cells = Roi(cx=roi.cx, cy=roi.cy, side=roi.side, size=g)
    return cv2.warpAffine(np.asarray(values, np.float32), cells.affine(), (int(shape[1]), int(shape[0])),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def roi_from_bbox(bbox_xywh, size: int, pad_ratio: float = 1.5) -> Roi:
    """Square ROI around a box [x, y, w, h] px: side = pad_ratio * max(w, h).

    The box covers pixels x .. x+w-1, so its centre is x + (w-1)/2 in pixel-centre coordinates.
    """
    x, y, w, h = (float(v) for v in bbox_xywh)
    return Roi(cx=x + (w - 1) / 2, cy=y + (h - 1) / 2, side=pad_ratio * max(w, h, 1.0), size=int(size))


VIEWS = (1, 3, 7, 11)
VIEW_SCALE, VIEW_SHIFT = 0.10, 0.05


def check_views(views: int) -> int:
    """views itself if it is a test-time view count (VIEWS); a SixdError otherwise."""
    if views not in VIEWS or isinstance(views, bool):
        raise SixdError(f"--views {views}: views must be one of {', '.join(map(str, VIEWS))}")
    return int(views)


def view_boxes(bbox_xywh, views: int, scale: float = VIEW_SCALE, shift: float = VIEW_SHIFT) -> np.ndarray:
    """(views, 4) boxes [x, y, w, h] px for test-time views of one box: the box itself, then the box
    scaled by 1 +- scale about its centre (3 views), shifted by +-shift w or +-shift h (7), and
    scaled and shifted diagonally (11), a fixed set so that a run is deterministic."""
    check_views(views)
    jit = [(1.0, 0.0, 0.0), (1 + scale, 0.0, 0.0), (1 - scale, 0.0, 0.0),
           (1.0, shift, 0.0), (1.0, -shift, 0.0), (1.0, 0.0, shift), (1.0, 0.0, -shift),
           (1 + scale, shift, shift), (1 - scale, -shift, shift), (1 + scale, -shift, -shift), (1 - scale, shift, -shift)]
    x, y, w, h = (float(v) for v in bbox_xywh)
    out = []
    for s, dx, dy in jit[:views]:
        cx, cy = x + w / 2 + dx * w, y + h / 2 + dy * h
        out.append([cx - s * w / 2, cy - s * h / 2, s * w, s * h])
    return np.array(out, np.float64)


def to_network_input(rois_rgb: np.ndarray) -> np.ndarray:
    """(B,R,R,3) uint8 RGB -> (B,3,R,R) float32 in [0, 1] (normalisation happens in the graph)."""
    x = np.asarray(rois_rgb, dtype=np.float32) / 255.0
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))
