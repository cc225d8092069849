"""read_rgb: one conversion to (H,W,3) uint8 RGB for every reader, reported when it changes the photo."""
import cv2
import numpy as np
import pytest

from sixd_infer.errors import SixdError
from sixd_infer.images import read_rgb


def test_colour_gray_16bit_and_alpha(tmp_path):
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0] = 200                                          # red
    cv2.imwrite(str(tmp_path / "c.png"), rgb[..., ::-1])
    out, note = read_rgb(tmp_path / "c.png", with_note=True)
    assert out.shape == (4, 5, 3) and out[0, 0].tolist() == [200, 0, 0] and note is None
    cv2.imwrite(str(tmp_path / "g8.png"), np.full((4, 5), 90, np.uint8))
    out, note = read_rgb(tmp_path / "g8.png", with_note=True)
    assert out[0, 0].tolist() == [90, 90, 90] and "grayscale" in note
    cv2.imwrite(str(tmp_path / "g16.png"), np.full((4, 5), 257 * 90, np.uint16))
    out, note = read_rgb(tmp_path / "g16.png", with_note=True)
    assert out.dtype == np.uint8 and out[0, 0].tolist() == [90, 90, 90] and "16-bit" in note
    bgra = np.dstack([rgb[..., ::-1], np.full((4, 5), 128, np.uint8)])
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    out, note = read_rgb(tmp_path / "a.png", with_note=True)
    assert out[0, 0].tolist() == [200, 0, 0] and "alpha" in note


def test_missing_and_undecodable(tmp_path):
    with pytest.raises(SixdError, match="not found"):
        read_rgb(tmp_path / "nope.png")
    (tmp_path / "x.png").write_bytes(b"not an image")
    with pytest.raises(SixdError, match="cannot read image"):
        read_rgb(tmp_path / "x.png")
