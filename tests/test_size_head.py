"""Scale-invariant depth (CDPN's SITE): the training target and the runtime's depth are inverses."""
import numpy as np

from sixd_infer.estimator import rescale_depth, size_head_depth
from sixd_infer.pnp import project
from sixd_infer.roi import roi_from_bbox


def test_target_and_depth_are_inverse():
    from importlib.util import find_spec
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    t = np.array([40.0, -25.0, 870.0])
    roi = roi_from_bbox([300, 200, 90, 70], 128)
    D = 108.99
    if find_spec("cv2") and find_spec("torch"):
        from sixd_models.datasets import log_size
        ls = log_size(K, t, D, roi.side)
    else:                                                    # the formula itself
        ls = np.log(np.sqrt(K[0, 0] * K[1, 1]) * D / (t[2] * roi.side))
    assert abs(size_head_depth(ls, K, D, roi.side) - 870.0) < 1e-9
    # a zoomed-out ROI of the same object gives a smaller log size, the same depth
    wide = roi_from_bbox([300, 200, 90, 70], 128, pad_ratio=3.0)
    ls2 = np.log(np.sqrt(K[0, 0] * K[1, 1]) * D / (t[2] * wide.side))
    assert ls2 < ls and abs(size_head_depth(ls2, K, D, wide.side) - 870.0) < 1e-9


def test_rescaled_translation_keeps_the_projection():
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    t = np.array([40.0, -25.0, 870.0])
    t2 = rescale_depth(t, 910.0)
    assert abs(t2[2] - 910.0) < 1e-9
    pts = np.zeros((1, 3))
    assert np.allclose(project(pts, np.eye(3), t, K), project(pts, np.eye(3), t2, K), atol=1e-9)
    assert np.array_equal(rescale_depth(np.array([1.0, 2.0, 0.0]), 500.0), [1.0, 2.0, 0.0])   # no ray: unchanged


def test_placeholders_are_no_estimate():
    from types import SimpleNamespace
    from sixd_infer.estimator import has_estimate
    t = np.array([40.0, -25.0, 910.0])
    R = cv2_rotation([0.3, -0.2, 0.9])
    assert has_estimate(SimpleNamespace(R=R, t=t))
    assert not has_estimate(SimpleNamespace(R=np.eye(3), t=np.zeros(3)))        # PnP's "no pose" placeholder
    assert not has_estimate(SimpleNamespace(R=R, t=-t))                          # behind the camera
    assert not has_estimate(SimpleNamespace(R=2 * R, t=t))                       # not a rotation
    assert not has_estimate(SimpleNamespace(R=R, t=np.array([0.0, np.nan, 900.0])))


def cv2_rotation(rvec):
    import cv2
    return cv2.Rodrigues(np.asarray(rvec, float))[0]
