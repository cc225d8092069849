"""Overlays: projected 3D bounding box, axes and keypoints of a pose, and 2D detection boxes, drawn with OpenCV."""
from __future__ import annotations

import cv2
import numpy as np

from .pnp import project


def box_corners(bbox_3d: dict) -> np.ndarray:
    """(8,3) mm corners from a models_info-style box {min_x, min_y, min_z, size_x, size_y, size_z}."""
    lo = np.array([bbox_3d["min_x"], bbox_3d["min_y"], bbox_3d["min_z"]], float)
    sz = np.array([bbox_3d["size_x"], bbox_3d["size_y"], bbox_3d["size_z"]], float)
    return np.array([lo + sz * np.array([i, j, k]) for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def put_label(img: np.ndarray, text: str, x: int, y: int, color) -> None:
    """Text whose baseline-left corner is (x, y) px, moved so that all of it lies inside the image."""
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
    x = int(min(max(x, 0), max(img.shape[1] - tw, 0)))
    y = int(min(max(y, th), max(img.shape[0] - base, th)))
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)


_EDGES = [(0, 1), (0, 2), (1, 3), (2, 3), (4, 5), (4, 6), (5, 7), (6, 7), (0, 4), (1, 5), (2, 6), (3, 7)]


def draw_pose(image_bgr: np.ndarray, R, t, K, bbox_3d: dict, axis_len: float, color=(0, 255, 0),
              keypoints_2d: np.ndarray | None = None, label: str | None = None) -> np.ndarray:
    """Draw box edges, RGB axes (x red, y green, z blue) and keypoints on a BGR image copy."""
    img = image_bgr.copy()
    if np.asarray(t, float).reshape(-1)[2] <= 0:
        return img
    c = project(box_corners(bbox_3d), R, t, K)
    if not np.isfinite(c).all():          # part of the box behind the camera: nothing sensible to draw
        return img
    for a, b in _EDGES:
        cv2.line(img, tuple(np.round(c[a]).astype(int)), tuple(np.round(c[b]).astype(int)), color, 2, cv2.LINE_AA)
    ax = project(np.array([[0, 0, 0], [axis_len, 0, 0], [0, axis_len, 0], [0, 0, axis_len]], float), R, t, K)
    o = tuple(np.round(ax[0]).astype(int))
    for i, col in ((1, (0, 0, 255)), (2, (0, 255, 0)), (3, (255, 0, 0))):
        if np.isfinite(ax[i]).all():
            cv2.line(img, o, tuple(np.round(ax[i]).astype(int)), col, 2, cv2.LINE_AA)
    if keypoints_2d is not None:
        for p in np.asarray(keypoints_2d):
            if np.all(np.isfinite(p)):
                cv2.circle(img, tuple(np.round(p).astype(int)), 2, (0, 255, 255), -1, cv2.LINE_AA)
    if label:
        put_label(img, label, int(c[:, 0].min()), int(c[:, 1].min()) - 5, color)
    return img


def draw_box(image_bgr: np.ndarray, bbox, color=(0, 200, 255), label: str | None = None) -> np.ndarray:
    """Draw a 2D box [x, y, w, h] px (edges at pixel boundaries) [and a label above it] on a BGR image copy."""
    img = image_bgr.copy()
    x, y, w, h = (float(v) for v in bbox)
    p0 = (int(round(x)), int(round(y)))
    p1 = (int(round(x + w)) - 1, int(round(y + h)) - 1)
    cv2.rectangle(img, p0, p1, color, 2, cv2.LINE_AA)
    if label:
        put_label(img, label, p0[0], p0[1] - 5, color)
    return img


def draw_mask(image_bgr: np.ndarray, mask: np.ndarray, color=(200, 200, 200)) -> np.ndarray:
    """The outline of an (H,W) bool mask drawn on the image (in place; returned)."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(image_bgr, contours, -1, color, 1, lineType=cv2.LINE_AA)
    return image_bgr
