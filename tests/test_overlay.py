"""Overlay labels stay inside the image."""
import cv2
import numpy as np

from sixd_infer.overlay import draw_box, put_label


def _extent(img):
    ys, xs = np.nonzero(img.max(-1))
    return xs.min(), xs.max() - xs.min() + 1, ys.min()


def test_a_label_at_the_edge_is_moved_inside_whole():
    text = "eggbox 0.87"
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
    img = np.zeros((60, 200, 3), np.uint8)
    put_label(img, text, -30, 2, (255, 255, 255))               # left of and above the image
    x0, width, y0 = _extent(img)
    assert x0 >= 0 and y0 >= 0 and width >= tw - 2               # all of the text is drawn
    naive = np.zeros_like(img)
    cv2.putText(naive, text, (-30, 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    assert not naive.any() or _extent(naive)[1] < tw - 10        # what the move prevents
    box = draw_box(np.zeros((120, 200, 3), np.uint8), [190, 0, 10, 20], label=text)
    assert _extent(box[:, :, :])[0] <= 200 - tw                  # a box at the right edge: label fits
