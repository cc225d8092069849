"""Detections re-scored by the pose network (sixd_infer.verify), on the shipped example render with
its ground-truth box and the shipped lmo8 bundle."""
import json
from pathlib import Path

import numpy as np
import pytest

from sixd_infer import PoseEstimator
from sixd_infer.bop.diagnose import box_iou, projected_box
from sixd_infer.bop.inout import Detection, load_camera
from sixd_infer.images import read_rgb
from sixd_infer.verify import (KEPT_SCALE, REFINE, blend_boxes, heatmap_confidence, in_doubt, pose_box, verify_detections,
                               verify_pairs)
from sixd_infer.roi import roi_from_bbox

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "eggbox"
DECOY = (322.0, 178.0, 138.0, 144.0)        # the GT box's size, around the purple distractor ball


@pytest.fixture(scope="module")
def scene():
    gt = tuple(float(v) for v in json.loads((EXAMPLE / "gt.json").read_text())["bbox"])
    return read_rgb(EXAMPLE / "000000.png"), gt, PoseEstimator.from_bundle("eggbox", threads=1)


def test_heatmap_peaks_are_high_on_the_object_and_low_elsewhere(scene):
    img, gt, est = scene
    on, off = heatmap_confidence(est, img, [gt, DECOY], [10, 10])
    assert 0.35 < on <= 1.0 and 0.0 <= off < 0.35 and on > 1.5 * off
    # one batch or one box at a time: the same figures
    assert heatmap_confidence(est, img, [DECOY], [10])[0] == pytest.approx(off, abs=1e-5)


def test_verify_puts_the_object_ahead_of_a_higher_scored_decoy(scene):
    """The decoy scores 0.6 at the detector, the eggbox 0.35: after verification the eggbox is first,
    each score is the detector's times its heatmap confidence, an object without a pose estimator
    keeps its detection, boxes below top_k are dropped, and the time grows by the verification's."""
    img, gt, est = scene
    dets = [Detection(10, DECOY, 0.6, 0.01), Detection(10, gt, 0.35, 0.01), Detection(10, (0.0, 0.0, 50.0, 50.0), 0.2, 0.01),
            Detection(3, (100.0, 100.0, 40.0, 40.0), 0.5, 0.01)]
    out = verify_detections(dets, img, {10: est}, top_k=2)
    on, off = heatmap_confidence(est, img, [gt, DECOY], [10, 10])
    eggs = [d for d in out if d.obj_id == 10]
    assert [d.bbox for d in eggs] == [gt, DECOY]                       # the third eggbox box: dropped
    assert eggs[0].score == pytest.approx(0.35 * on, rel=1e-4) and eggs[1].score == pytest.approx(0.6 * off, rel=1e-4)
    other = [d for d in out if d.obj_id == 3]
    assert len(other) == 1 and other[0].score == 0.5 and other[0].bbox == (100.0, 100.0, 40.0, 40.0)
    assert all(d.time > 0.01 for d in out)
    assert [d.score for d in out] == sorted((d.score for d in out), reverse=True)
    assert verify_detections([], img, {10: est}) == []


def test_gate_verifies_only_an_object_whose_order_is_in_doubt(scene):
    """With a gate of 0.7, a best box far ahead of the second (0.35 < 0.7 x 0.6) and a lone box keep
    the detector's order, their scores scaled by KEPT_SCALE; a close second (0.45 >= 0.7 x 0.6) is
    verified, and then the eggbox's own box goes first. The default (gate 0) verifies every object."""
    img, gt, est = scene
    far = verify_detections([Detection(10, DECOY, 0.6, 0.01), Detection(10, gt, 0.35, 0.01)], img, {10: est}, gate=0.7)
    assert [(d.bbox, d.score) for d in far] == [(DECOY, pytest.approx(0.6 * KEPT_SCALE)), (gt, pytest.approx(0.35 * KEPT_SCALE))]
    lone = verify_detections([Detection(10, gt, 0.3, 0.01)], img, {10: est}, gate=0.7, kept_scale=1.0)
    assert [(d.bbox, d.score) for d in lone] == [(gt, 0.3)]
    close = verify_detections([Detection(10, DECOY, 0.6, 0.01), Detection(10, gt, 0.45, 0.01)], img, {10: est},
                              gate=0.7)
    on, off = heatmap_confidence(est, img, [gt, DECOY], [10, 10])
    assert [d.bbox for d in close] == [gt, DECOY] and close[0].score == pytest.approx(0.45 * on, rel=1e-4)
    every = verify_detections([Detection(10, gt, 0.3, 0.01)], img, {10: est})
    assert every[0].score == pytest.approx(0.3 * on, rel=1e-4)


def test_in_doubt_splits_boxes_by_the_gate_and_keeps_other_objects():
    """Per verified object: its top_k go to verification when the second box is within the gate, else
    they are kept; an object that is not verified keeps all its boxes, and nothing is lost."""
    box = (0.0, 0.0, 10.0, 10.0)
    dets = [Detection(1, box, 0.9), Detection(1, box, 0.2), Detection(1, box, 0.1),        # far ahead: kept
            Detection(5, box, 0.5), Detection(5, box, 0.4), Detection(5, box, 0.39), Detection(5, box, 0.3),
            Detection(3, box, 0.8), Detection(3, box, 0.7)]                                # not verified
    todo, kept = in_doubt(dets, {1, 5}, top_k=3, gate=0.7)
    assert [(d.obj_id, d.score) for d in todo] == [(5, 0.5), (5, 0.4), (5, 0.39)]
    assert sorted((d.obj_id, d.score) for d in kept) == [(1, 0.1), (1, 0.2), (1, 0.9), (3, 0.7), (3, 0.8)]
    assert len(in_doubt(dets, {1, 5}, top_k=3)[0]) == 6                        # default: every object


def test_blend_boxes_averages_the_corners():
    a, b = (10.0, 20.0, 100.0, 50.0), (30.0, 40.0, 60.0, 30.0)
    assert blend_boxes(a, b, 1.0) == pytest.approx(a) and blend_boxes(a, b, 0.0) == pytest.approx(b)
    # corners (10,20)-(110,70) and (30,40)-(90,70): halfway (20,30)-(100,70)
    assert blend_boxes(a, b, 0.5) == pytest.approx((20.0, 30.0, 80.0, 40.0))
    assert blend_boxes(a, b, 0.75) == pytest.approx((15.0, 25.0, 90.0, 45.0))


def test_pose_box_is_the_projected_object_at_its_true_pose(scene):
    """The box of the 3D keypoints at the pose the heatmaps of the GT box give, against the same keypoints
    projected at the GT pose (gt.json): corners within 12 px, IoU > 0.85; the GT box of the whole model too."""
    img, gt, est = scene
    K = load_camera(EXAMPLE / "camera.json")
    g = json.loads((EXAMPLE / "gt.json").read_text())
    R, t = np.array(g["R"]).reshape(3, 3), np.array(g["t"], float)
    roi = roi_from_bbox(gt, est.roi_size, est.pad_ratio)
    hm, _, ls = est.initialize(roi.crop(img)[None], est.object_index([10]))
    pb = pose_box(est, 10, roi, hm[0], float(ls[0]), K, img.shape[1], img.shape[0])
    truth = projected_box(est.objects[10].keypoints_3d, R, t, K, img.shape[1], img.shape[0])
    assert box_iou(pb, truth) > 0.85 and box_iou(pb, gt) > 0.85
    corners = lambda b: np.array([b[0], b[1], b[0] + b[2], b[1] + b[3]])
    assert np.abs(corners(pb) - corners(truth)).max() < 12.0


def test_verify_with_the_camera_refines_a_shifted_box_toward_the_object(scene):
    """Given K, a box shifted off the eggbox comes back closer to it (IoU with the GT box up by > 0.04), and it
    is exactly REFINE x the box + (1 - REFINE) x its pose box; without K, or with refine 1, the box is kept;
    verify_pairs names the detection each verified box came from."""
    img, gt, est = scene
    K = load_camera(EXAMPLE / "camera.json")
    shifted = (gt[0] + 0.2 * gt[2], gt[1] - 0.1 * gt[3], 0.85 * gt[2], 1.1 * gt[3])
    d = Detection(10, shifted, 0.5, 0.01)
    out = verify_detections([d], img, {10: est}, K=K)[0]
    assert box_iou(out.bbox, gt) > box_iou(shifted, gt) + 0.04
    roi = roi_from_bbox(shifted, est.roi_size, est.pad_ratio)
    hm, _, ls = est.initialize(roi.crop(img)[None], est.object_index([10]))
    pb = pose_box(est, 10, roi, hm[0], float(ls[0]), K, img.shape[1], img.shape[0])
    assert out.bbox == pytest.approx(blend_boxes(shifted, pb, REFINE), abs=1e-6)
    assert verify_detections([d], img, {10: est})[0].bbox == shifted
    assert verify_detections([d], img, {10: est}, K=K, refine=1.0)[0].bbox == shifted
    (src, v), = verify_pairs([d], img, {10: est}, K=K)
    assert src == d and v.bbox == out.bbox and v.score == pytest.approx(out.score)
