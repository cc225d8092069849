"""ROI crop, dynamic zoom-in and the exact inverse map."""
import cv2
import numpy as np

import pytest

from sixd_infer.roi import Roi, roi_from_bbox


def test_roundtrip_image_roi_norm_exact():
    rng = np.random.default_rng(0)
    roi = roi_from_bbox([101.0, 57.0, 83.0, 61.0], 128, 1.5)
    uv = rng.uniform(0, 640, (200, 2))
    assert np.allclose(roi.roi_to_image(roi.image_to_roi(uv)), uv, atol=1e-9)
    assert np.allclose(roi.norm_to_image(roi.image_to_norm(uv)), uv, atol=1e-9)


def test_crop_keypoints_roundtrip_through_pixels():
    """A bright pixel at a keypoint lands, after crop, where the forward map says; the inverse map
    returns the original pixel exactly."""
    img = np.zeros((480, 640, 3), np.uint8)
    roi = Roi(cx=300.5, cy=200.5, side=128.0, size=128)     # scale 1: pixels map to pixels
    pts = np.array([[270, 180], [320, 230], [300, 200]])
    for u, v in pts:
        img[v, u] = 255
    crop = roi.crop(img)
    r = roi.image_to_roi(pts)
    for (ur, vr) in r:
        assert crop[int(round(vr)), int(round(ur)), 0] == 255
    found = np.argwhere(crop[..., 0] == 255)[:, ::-1]
    back = roi.roi_to_image(found)
    assert sorted(map(tuple, np.round(back).astype(int))) == sorted(map(tuple, pts))


def test_norm_extent_and_centre():
    roi = roi_from_bbox([0, 0, 64, 64], 64, 1.0)
    assert np.allclose(roi.image_to_norm([roi.cx, roi.cy]), [0, 0])
    # The ROI's outer pixel edges are at -1 and +1.
    assert np.allclose(roi.image_to_norm([-0.5, roi.cy]), [-1, 0])
    assert np.allclose(roi.image_to_norm([63.5, 63.5]), [1, 1])


def test_dynamic_zoom_in_bounds():
    from sixd_models.datasets import dynamic_zoom_in
    rng = np.random.default_rng(1)
    bb = [100, 100, 40, 80]
    base = roi_from_bbox(bb, 128, 1.5)
    for _ in range(100):
        r = dynamic_zoom_in(bb, 128, rng, 1.5, scale=0.25, shift=0.25)
        assert 0.75 * base.side - 1e-9 <= r.side <= 1.25 * base.side + 1e-9
        assert abs(r.cx - base.cx) <= 10 + 1e-9 and abs(r.cy - base.cy) <= 20 + 1e-9


def test_shrinking_crop_is_antialiased_and_keeps_its_geometry():
    """A 3.9x shrink of 1-px stripes gives their mean grey (not aliased bands); a smooth blob lands
    where the affine map says, to a hundredth of an ROI pixel; enlarging crops are untouched."""
    H, W = 480, 640
    stripes = np.zeros((H, W, 3), np.uint8)
    stripes[:, ::2] = 255
    roi = roi_from_bbox([100, 100, 250, 250], 64, 1.0)                     # 250 px -> 64 px
    out = roi.crop(stripes).astype(float)
    assert abs(out.mean() - 127.5) < 3 and out.std() < 3
    aliased = cv2.warpAffine(stripes, roi.affine(), (64, 64), flags=cv2.INTER_LINEAR).astype(float)
    assert aliased.std() > 50                                               # what the blur prevents

    yy, xx = np.mgrid[0:H, 0:W]
    blob = (255 * np.exp(-((xx - 301.3) ** 2 + (yy - 207.8) ** 2) / (2 * 12.0 ** 2))).astype(np.float32)
    crop = roi.crop(blob[..., None].repeat(3, -1))[..., 0]
    ys, xs = np.mgrid[0:64, 0:64]
    centre = np.array([(crop * xs).sum(), (crop * ys).sum()]) / crop.sum()
    np.testing.assert_allclose(centre, roi.image_to_roi([301.3, 207.8]), atol=0.01)

    big = roi_from_bbox([300, 200, 40, 40], 64, 1.5)                        # 60 px -> 64 px
    np.testing.assert_array_equal(big.crop(stripes), cv2.warpAffine(
        stripes, big.affine(), (64, 64), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0))
    edge = roi_from_bbox([-200, -200, 300, 300], 64, 1.0)                   # partly outside: zeros there
    assert (edge.crop(np.full((H, W, 3), 200, np.uint8))[:30, :30] == 0).all()
    assert (roi_from_bbox([2000, 2000, 300, 300], 64, 1.0).crop(stripes) == 0).all()


def test_view_boxes_are_the_box_then_scaled_then_shifted_copies():
    from sixd_infer.errors import SixdError
    from sixd_infer.roi import view_boxes
    box = [100.0, 50.0, 40.0, 80.0]
    v = view_boxes(box, 11)
    assert v.shape == (11, 4)
    np.testing.assert_allclose(v[0], box)
    centre = lambda b: b[:2] + b[2:] / 2
    for b in v[:3]:
        np.testing.assert_allclose(centre(b), [120.0, 90.0])          # views 1, 2: same centre
    np.testing.assert_allclose(v[1, 2:], [44.0, 88.0])
    np.testing.assert_allclose(v[2, 2:], [36.0, 72.0])
    np.testing.assert_allclose(centre(v[3]) - [120.0, 90.0], [2.0, 0.0])   # +5 % of w
    np.testing.assert_allclose(centre(v[6]) - [120.0, 90.0], [0.0, -4.0])  # -5 % of h
    np.testing.assert_allclose(v[7, 2:], [44.0, 88.0])
    np.testing.assert_allclose(view_boxes(box, 3), v[:3])
    assert len({tuple(b) for b in v}) == 11
    with pytest.raises(SixdError, match="views must be one of"):
        view_boxes(box, 2)
