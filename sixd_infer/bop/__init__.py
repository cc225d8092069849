"""BOP files and BOP-split work, split by concern as bop_toolkit splits ``inout``, ``pose_error``,
``pose_matching`` and ``score``: dataset IO (`inout`), detections (`detections`), the results CSV
(`results`), batch runs over a split (`batch`), evaluation (`evaluate`) and error budgets
(`diagnose`). The file-format names are re-exported here: ``from sixd_infer.bop import load_camera``.
"""
from .detections import DetectionCheck, check_detections, load_detections, top_detections, write_detections
from .inout import (IMAGE_EXTS, RESULTS_HEADER, BopDataset, Detection, Estimate, GtPose, ImageKey, ObjectInfo,
                    Target, camera_from_dict, camera_size, load_camera, load_model_points, load_models_info, load_scene_camera,
                    load_scene_gt, load_targets, read_json, subsample_points)
from .results import ResultsWriter, format_results_row, progress_path, read_results, write_results

__all__ = [n for n in dir() if not n.startswith("_")]
