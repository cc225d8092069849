"""Detections re-scored by the pose network (sixd_infer.verify), on the shipped example render with
its ground-truth box and the shipped lmo8 bundle."""
import json
from pathlib import Path

import numpy as np
import pytest

from sixd_infer import PoseEstimator
from sixd_infer.bop.inout import Detection
from sixd_infer.images import read_rgb
from sixd_infer.verify import KEPT_SCALE, heatmap_confidence, in_doubt, verify_detections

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
