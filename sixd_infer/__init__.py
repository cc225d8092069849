"""sixd_infer: the torch-free 6D-Diff runtime (onnxruntime, numpy, OpenCV, trimesh).

    from sixd_infer import PoseEstimator
    est = PoseEstimator.from_bundle("duck")
    pose = est.predict(image_rgb, K, bbox_xywh)   # pose.R (3,3), pose.t (3,) mm
"""
from .errors import SixdError

__all__ = ["PoseEstimator", "Pose", "SixdError"]


def __getattr__(name):
    if name in ("PoseEstimator", "Pose"):
        from . import estimator
        return getattr(estimator, name)
    raise AttributeError(name)
