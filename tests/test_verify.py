"""Detections re-scored by the pose network (sixd_infer.verify), on the shipped example render with
its ground-truth box and the shipped lmo8 bundle."""
import json
from pathlib import Path

import numpy as np
import pytest

from sixd_infer import PoseEstimator
from sixd_infer.bop.inout import Detection
from sixd_infer.images import read_rgb
from sixd_infer.verify import heatmap_confidence, verify_detections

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
