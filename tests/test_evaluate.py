"""Evaluation: hand-computed synthetic cases, and the real peer results on the shared LM-O
subset, pinned after an independent brute-force recomputation inside the test."""
import csv
import json
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from sixd_cli.evaluate import eval_command
from sixd_infer.bop import Estimate, Target, write_results
from sixd_infer.errors import SixdError
from sixd_infer.bop.evaluate import evaluate, match_errors

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
LMO = SHARED / "lmo"
PEER = sorted((SHARED / "bop_results").glob("*.csv")) if SHARED.is_dir() else []
needs_real = pytest.mark.skipif(not (LMO.is_dir() and PEER), reason="shared LM-O data not present")

I3 = np.eye(3)
ROT_Z180 = np.diag([-1.0, -1.0, 1.0])


def app():
    a = typer.Typer()
    a.command("eval")(eval_command)
    a.command("noop")(lambda: None)  # two commands: typer keeps "eval" as a subcommand
    return a


# ----------------------------------------------------------------------------- synthetic
@pytest.fixture
def root(tmp_path):
    """obj 1: cube corners +-50 mm (points 100 mm apart), diameter 100, no symmetry.
    obj 2: a 80x40x20 box grid, symmetric under 180 deg about z, diameter 90.
    Scene 1: images 0, 1, 2 on disk; GT for 0 and 1; targets also name image 3 (not on disk)."""
    import trimesh

    r = tmp_path / "ds"
    (r / "models").mkdir(parents=True)
    sym = np.eye(4)
    sym[:3, :3] = ROT_Z180
    (r / "models" / "models_info.json").write_text(json.dumps({
        "1": {"diameter": 100.0},
        "2": {"diameter": 90.0, "symmetries_discrete": [sym.reshape(-1).tolist()]}}))
    cube = np.array([[x, y, z] for x in (-50, 50) for y in (-50, 50) for z in (-50, 50)], float)
    g = np.linspace(-1, 1, 5)
    box = np.array([[x * 40, y * 20, z * 10] for x in g for y in g for z in g])
    trimesh.PointCloud(cube).export(r / "models" / "obj_000001.ply")
    trimesh.PointCloud(box).export(r / "models" / "obj_000002.ply")
    scene = r / "test" / "000001"
    (scene / "rgb").mkdir(parents=True)
    for im in (0, 1, 2):
        cv2.imwrite(str(scene / "rgb" / f"{im:06d}.png"), np.zeros((4, 4, 3), np.uint8))

    def gt(obj, t):
        return {"obj_id": obj, "cam_R_m2c": I3.reshape(-1).tolist(), "cam_t_m2c": list(t)}

    (scene / "scene_gt.json").write_text(json.dumps({
        "0": [gt(1, [0, 0, 500]), gt(2, [0, 0, 700])],
        "1": [gt(1, [0, 0, 500]), gt(1, [200, 0, 500]), gt(2, [0, 0, 800])]}))
    (r / "camera.json").write_text(json.dumps({"fx": 500, "fy": 500, "cx": 2, "cy": 2}))
    (r / "test_targets_bop19.json").write_text(json.dumps([
        {"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 1},
        {"scene_id": 1, "im_id": 0, "obj_id": 2, "inst_count": 1},
        {"scene_id": 1, "im_id": 1, "obj_id": 1, "inst_count": 2},
        {"scene_id": 1, "im_id": 1, "obj_id": 2, "inst_count": 1},
        {"scene_id": 1, "im_id": 2, "obj_id": 1, "inst_count": 1},
        {"scene_id": 1, "im_id": 3, "obj_id": 1, "inst_count": 1}]))
    return r


def est(im, obj, score, t, R=I3):
    return Estimate(1, im, obj, score, np.asarray(R, float), np.asarray(t, float), 0.5)


SYNTH = [
    est(0, 1, 0.9, [5, 0, 500]),        # top score: ADD 5 < 10 -> correct
    est(0, 1, 0.5, [0, 0, 500]),        # not among the inst_count=1 best: ignored
    est(0, 2, 0.8, [0, 0, 700], ROT_Z180),  # turned by the symmetry: ADD-S 0 -> correct
    est(1, 1, 0.9, [12, 0, 500]),       # 12 >= 10 from instance A: no match at 0.1 d
    est(1, 1, 0.8, [3, 0, 500]),        # 3 from A -> matches A
    est(1, 1, 0.7, [201, 0, 500]),      # third best, inst_count 2: ignored
    est(2, 1, 0.9, [0, 0, 500]),        # image without GT: its target is skipped
    est(5, 1, 0.9, [0, 0, 500]),        # an image that is in no target
    # image 1 obj 2: no estimate -> failure
]


def test_synthetic_by_hand(root, tmp_path):
    csv_path = tmp_path / "r.csv"
    write_results(csv_path, SYNTH)
    rep = evaluate(csv_path, root)
    o1, o2 = rep["objects"]["1"], rep["objects"]["2"]
    assert (o1["metric"], o2["metric"]) == ("ADD", "ADD-S")
    # obj 1: 3 target instances, correct: image 0 and instance A of image 1
    assert (o1["n_targets"], o1["n_correct"], o1["n_missing"]) == (3, 2, 0)
    assert o1["add_s_01d"] == pytest.approx(200 / 3)
    # AUC matching without threshold: est 0.9 takes A (12), est 0.8 then B (197 > 100 -> fail)
    # errors [5, 12, inf]: (2 * 100 - 5) / (3 * 100)
    assert o1["auc_add_s"] == pytest.approx(100 * 195 / 300)
    assert o1["auc_adds"] == pytest.approx(100 * 195 / 300)  # cube corners: ADD-S = offset
    # obj 2: image 0 correct (ADD-S 0), image 1 missing; AUC errors [0, inf] -> 0.5
    assert (o2["n_targets"], o2["n_correct"], o2["n_missing"]) == (2, 1, 1)
    assert o2["add_s_01d"] == pytest.approx(50)
    assert o2["auc_adds"] == pytest.approx(50) and o2["auc_add_s"] == pytest.approx(50)
    assert rep["mean"]["add_s_01d"] == pytest.approx((200 / 3 + 50) / 2)
    assert rep["mean"]["n_targets"] == 5 and rep["mean"]["n_objects"] == 2
    # rotations: obj 1 all exact; obj 2 exact up to its symmetry in image 0, missing in image 1
    assert o1["rot_lt30"] == 100 and o1["rot_err_median_deg"] == pytest.approx(0, abs=1e-9)
    assert o2["rot_lt30"] == 50 and o2["rot_err_median_deg"] is None
    meta = rep["meta"]
    assert meta["skipped_no_image"] == 1 and meta["skipped_no_gt"] == 1
    notes = " | ".join(meta["notes"])
    assert "skipped 1 targets in 1 images not present" in notes
    assert "skipped 1 targets in 1 images without ground truth" in notes
    assert "ignored 2 estimates in 2 images without an evaluated target" in notes
    assert "ignored 2 lower-scoring estimates beyond a target's inst_count" in notes
    assert meta["n_estimates"] == len(SYNTH) and meta["n_estimates_used"] == 4


def test_same_estimates_without_the_symmetry_fail(root, tmp_path):
    info = json.loads((root / "models" / "models_info.json").read_text())
    del info["2"]["symmetries_discrete"]
    (root / "models" / "models_info.json").write_text(json.dumps(info))
    o2 = evaluate(SYNTH, root)["objects"]["2"]
    assert o2["metric"] == "ADD" and o2["n_correct"] == 0
    assert o2["auc_adds"] == pytest.approx(50)  # ADD-S is still 0 for the turned box


def test_targets_objects_and_bad_input(root):
    rep = evaluate(SYNTH, root, objects="1")
    assert list(rep["objects"]) == ["1"]
    rep = evaluate(SYNTH, root, targets=[Target(1, 0, 2, 1)])
    assert list(rep["objects"]) == ["2"] and rep["objects"]["2"]["add_s_01d"] == 100
    with pytest.raises(SixdError, match="unknown object 'goose'"):
        evaluate(SYNTH, root, objects="goose")
    with pytest.raises(SixdError, match="no target of .* can be evaluated: 1 without image"):
        evaluate(SYNTH, root, targets=[Target(1, 3, 1, 1)])
    with pytest.raises(SixdError, match="object 1 is listed twice"):
        evaluate(SYNTH, root, targets=[Target(1, 0, 1, 1), Target(1, 0, 1, 1)])
    with pytest.raises(SixdError, match=r"objects \[7\] are not in .*models_info.json"):
        evaluate(SYNTH, root, targets=[Target(1, 0, 7, 1)])
    rep = evaluate([est(0, 9, 0.9, [0, 0, 500])], root)
    notes = " | ".join(rep["meta"]["notes"])
    assert "objects not in models_info.json: [9]" in notes
    assert "no estimate matches any evaluated target" in notes
    assert "estimates of objects that are not a target in their image" in notes
    assert rep["mean"]["add_s_01d"] == 0


def test_match_errors_greedy_by_score():
    E = np.array([[3.0, 1.0],   # best score: takes GT 1 (lowest error)
                  [2.0, 0.5],   # GT 1 taken: GT 0
                  [0.1, 0.1]])  # beyond inst_count
    assert match_errors(E, 2).tolist() == [1.0, 2.0]
    assert match_errors(E, 2, threshold=1.5).tolist() == [1.0, np.inf]
    assert match_errors(E, 3).tolist() == [1.0, 2.0, np.inf]  # 3rd: no GT left
    assert match_errors(np.zeros((0, 2)), 2).tolist() == [np.inf, np.inf]
    assert match_errors(np.zeros((2, 0)), 1).tolist() == [np.inf]
    # an estimate above threshold does not use up a GT (bop_toolkit)
    E2 = np.array([[20.0, 50.0], [5.0, 60.0]])
    assert match_errors(E2, 2, threshold=10).tolist() == [5.0, np.inf]


# ----------------------------------------------------------------------------- CLI
def test_cli_synthetic_and_errors(root, tmp_path):
    csv_path = tmp_path / "r.csv"
    write_results(csv_path, SYNTH)
    out = tmp_path / "e.json"
    res = CliRunner().invoke(app(), ["eval", str(csv_path), "--dataset", str(root),
                                     "--json", str(out)])
    assert res.exit_code == 0, res.output
    assert "mean" in res.output and "note:" in res.output
    rep = json.loads(out.read_text())
    assert set(rep) >= {"objects", "mean"}
    assert set(rep["objects"]["1"]) >= {"name", "n_targets", "add_s_01d", "auc_adds", "auc_add_s"}
    assert set(rep["mean"]) >= {"add_s_01d", "auc_adds", "auc_add_s"}
    cases = [
        (["eval", str(csv_path), "--dataset", str(tmp_path / "nope")], "dataset root not found"),
        (["eval", str(tmp_path / "none.csv"), "--dataset", str(root)], "results file not found"),
        (["eval", str(csv_path), "--dataset", str(root), "--objects", "goose"], "unknown object"),
    ]
    bad = tmp_path / "bad.csv"
    bad.write_text(csv_path.read_text().replace(",0.5\n", ",oops\n", 1))
    cases.append((["eval", str(bad), "--dataset", str(root)], "bad.csv:2: malformed results row"))
    for argv, msg in cases:
        res = CliRunner().invoke(app(), argv)
        assert res.exit_code == 1, res.output
        assert msg in res.output and "error:" in res.output
        assert "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1


# ----------------------------------------------------------------------------- real data
def subsample(v, m):
    """The documented rule, restated: m rows evenly spaced in file order."""
    if m is None or len(v) <= m:
        return v
    return v[np.unique(np.round(np.linspace(0, len(v) - 1, m)).astype(int))]


def brute_force_eval(results_csv, lmo, max_points):
    """A second, independent computation: csv module + json + trimesh vertices, ADD and ADD-S by
    brute force in the camera frame, greedy matching, AUC by its closed form."""
    import trimesh
    from scipy.spatial.distance import cdist

    info = json.loads((lmo / "models" / "models_info.json").read_text())
    targets = json.loads((lmo / "test_targets_bop19.json").read_text())
    rows: dict = {}
    with open(results_csv) as f:
        for r in csv.DictReader(f):
            key = (int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"]))
            rows.setdefault(key, []).append(
                (float(r["score"]), np.array(r["R"].split(), float).reshape(3, 3),
                 np.array(r["t"].split(), float)))
    gts: dict = {}
    for scene in sorted((lmo / "test").iterdir()):
        for im, insts in json.loads((scene / "scene_gt.json").read_text()).items():
            gts[(int(scene.name), int(im))] = insts
    on_disk = {(int(p.parent.parent.name), int(p.stem)) for p in lmo.glob("test/*/rgb/*.png")}
    pts = {}
    out: dict = {}
    for t in targets:
        s, i, o, n = t["scene_id"], t["im_id"], t["obj_id"], t["inst_count"]
        if (s, i) not in on_disk or (s, i) not in gts:
            continue
        if o not in pts:
            v = np.asarray(trimesh.load(lmo / "models" / f"obj_{o:06d}.ply", process=False).vertices)
            pts[o] = subsample(v, max_points)
        P = pts[o]
        sym = bool(info[str(o)].get("symmetries_discrete") or info[str(o)].get("symmetries_continuous"))
        ests = sorted(rows.get((s, i, o), []), key=lambda e: -e[0])[:n]
        g_list = [g for g in gts[(s, i)] if g["obj_id"] == o]
        add_m = np.full((len(ests), len(g_list)), np.inf)
        adds_m = np.full((len(ests), len(g_list)), np.inf)
        for a, (_, Re, te) in enumerate(ests):
            pe = P @ Re.T + te
            for b, g in enumerate(g_list):
                pg = P @ np.array(g["cam_R_m2c"]).reshape(3, 3).T + np.array(g["cam_t_m2c"])
                add_m[a, b] = np.linalg.norm(pe - pg, axis=1).mean()
                adds_m[a, b] = cdist(pg, pe).min(1).mean()  # all pairs, no tree
        used_m = adds_m if sym else add_m
        acc = out.setdefault(o, {"used": [], "adds": [], "correct": 0, "sym": sym})
        for m, key, th in ((used_m, "used", None), (adds_m, "adds", None),
                           (used_m, "correct", 0.1 * info[str(o)]["diameter"])):
            taken, errs = set(), []
            for a in range(len(ests)):
                cand = [(m[a, b], b) for b in range(len(g_list))
                        if b not in taken and (th is None or m[a, b] < th)]
                if cand:
                    e, b = min(cand)
                    taken.add(b)
                    errs.append(e)
            if key == "correct":
                acc["correct"] += min(len(errs), n)
            else:
                acc[key].extend(errs + [math.inf] * (n - len(errs)))

    def auc_closed(errs, mx=100.0):
        d = sorted(e for e in errs if e <= mx)
        if not d:
            return 0.0
        return (len(d) * mx - sum(d[:-1])) / (len(errs) * mx)

    return {o: {"n_targets": len(a["used"]), "n_correct": a["correct"],
                "add_s_01d": 100 * a["correct"] / len(a["used"]),
                "auc_adds": 100 * auc_closed(a["adds"]), "auc_add_s": 100 * auc_closed(a["used"])}
            for o, a in out.items()}


# evaluate(PEER, LMO, max_points=500), cross-checked by brute_force_eval below (500 points keep
# the brute force fast; the sparser models inflate ADD-S a little: eggbox 51 vs 58 correct):
# obj: (n_targets, n_correct, auc_adds %, auc_add_s %)
PINNED_500 = {
    1: (89, 31, 71.43366799, 66.67218814),
    5: (99, 57, 75.89583796, 57.57008357),
    6: (81, 27, 41.53821992, 39.46871724),
    8: (100, 56, 63.03145348, 55.15483078),
    9: (92, 41, 75.35310251, 70.56543258),
    10: (89, 51, 62.09882305, 62.09882305),
    11: (67, 39, 57.71127058, 57.71127058),
    12: (100, 7, 57.93655108, 39.70402966),
}
# evaluate(PEER, LMO) with all model vertices (the default): ADD(-S) 0.1 d recall per object
PINNED_FULL_CORRECT = {1: 31, 5: 57, 6: 27, 8: 56, 9: 41, 10: 58, 11: 40, 12: 7}


@needs_real
def test_real_peer_results_subsampled_cross_checked():
    rep = evaluate(PEER[0], LMO, max_points=500)
    ref = brute_force_eval(PEER[0], LMO, 500)
    assert sorted(int(k) for k in rep["objects"]) == sorted(ref) == sorted(PINNED_500)
    for k, o in rep["objects"].items():
        r = ref[int(k)]
        assert (o["n_targets"], o["n_correct"]) == (r["n_targets"], r["n_correct"]), k
        for key in ("add_s_01d", "auc_adds", "auc_add_s"):
            assert o[key] == pytest.approx(r[key], abs=1e-6), (k, key)
        n, c, auc_s, auc_used = PINNED_500[int(k)]
        assert (o["n_targets"], o["n_correct"]) == (n, c)
        assert o["add_s_01d"] == pytest.approx(100 * c / n, abs=1e-9)
        assert o["auc_adds"] == pytest.approx(auc_s, abs=1e-6)
        assert o["auc_add_s"] == pytest.approx(auc_used, abs=1e-6)
    assert rep["mean"]["n_targets"] == 717
    assert rep["mean"]["add_s_01d"] == pytest.approx(
        np.mean([100 * c / n for n, c, _, _ in PINNED_500.values()]))
    assert rep["meta"]["n_images_evaluated"] == 100  # the 100 images in the shared subset
    assert rep["meta"]["n_estimates"] == 1645


@needs_real
def test_real_peer_duck_all_vertices():
    """The default (all 7912 duck vertices): the issue's duck number, 44.6."""
    import trimesh
    from scipy.spatial import cKDTree

    rep = evaluate(PEER[0], LMO, objects="duck")
    o = rep["objects"]["9"]
    assert list(rep["objects"]) == ["9"] and rep["meta"]["model_points"]["9"] == 7912
    assert (o["n_targets"], o["n_correct"], o["n_missing"]) == (92, 41, 14)
    assert round(o["add_s_01d"], 1) == 44.6
    assert o["auc_adds"] == pytest.approx(76.37760845, abs=1e-6)
    assert o["auc_add_s"] == pytest.approx(70.60470236, abs=1e-6)
    # independently: ADD by brute force, ADD-S with a tree on the estimated-pose points (as
    # bop_toolkit does; brute-force ADD-S on 7912 points would be too slow for a test)
    v = np.asarray(trimesh.load(LMO / "models" / "obj_000009.ply", process=False).vertices)
    gt = json.loads((LMO / "test" / "000002" / "scene_gt.json").read_text())
    best: dict = {}
    with open(PEER[0]) as f:
        for r in csv.DictReader(f):
            if r["obj_id"] == "9" and (r["im_id"] not in best or float(r["score"]) > best[r["im_id"]][0]):
                best[r["im_id"]] = (float(r["score"]), np.array(r["R"].split(), float).reshape(3, 3),
                                    np.array(r["t"].split(), float))
    targets = [t for t in json.loads((LMO / "test_targets_bop19.json").read_text()) if t["obj_id"] == 9]
    add_e, adds_e = [], []
    for t in targets:
        g = [g for g in gt[str(t["im_id"])] if g["obj_id"] == 9][0]
        pg = v @ np.array(g["cam_R_m2c"]).reshape(3, 3).T + g["cam_t_m2c"]
        if str(t["im_id"]) not in best:
            add_e.append(math.inf)
            adds_e.append(math.inf)
            continue
        _, R, tt = best[str(t["im_id"])]
        pe = v @ R.T + tt
        add_e.append(np.linalg.norm(pe - pg, axis=1).mean())
        adds_e.append(cKDTree(pe).query(pg)[0].mean())  # bop_toolkit's way: tree on estimate
    d = 108.99920102331026
    assert sum(e < 0.1 * d for e in add_e) == 41
    for errs, key in ((add_e, "auc_add_s"), (adds_e, "auc_adds")):
        fin = sorted(e for e in errs if e <= 100)
        assert o[key] == pytest.approx(100 * (len(fin) * 100 - sum(fin[:-1])) / (len(errs) * 100))


@needs_real
def test_cli_real_duck(tmp_path):
    out = tmp_path / "e.json"
    res = CliRunner().invoke(app(), ["eval", str(PEER[0]), "--dataset", str(LMO), "--objects",
                                     "duck", "--max-points", "500", "--json", str(out)])
    assert res.exit_code == 0, res.output
    assert "duck" in res.output
    rep = json.loads(out.read_text())
    assert rep["objects"]["9"]["name"] == "duck"
    assert rep["objects"]["9"]["auc_adds"] == pytest.approx(PINNED_500[9][2], abs=1e-6)


@needs_real
@pytest.mark.skipif(not os.environ.get("SIXD_SLOW_TESTS"), reason="~20 s; set SIXD_SLOW_TESTS=1")
def test_real_peer_all_vertices_all_objects():
    """The default evaluation of the whole shared subset: mean ADD(-S) 44.8 as the issue says."""
    rep = evaluate(PEER[0], LMO)
    assert {int(k): o["n_correct"] for k, o in rep["objects"].items()} == PINNED_FULL_CORRECT
    assert round(rep["mean"]["add_s_01d"], 1) == 44.8
    assert rep["mean"]["auc_adds"] == pytest.approx(64.33695075, abs=1e-6)
    assert rep["mean"]["auc_add_s"] == pytest.approx(56.43201700, abs=1e-6)


@needs_real
def test_non_rotations_cannot_game_add_s(tmp_path):
    """R = 0 (or 1e-9 I) with any t once scored ADD-S 100 % on eggbox and glue: such rows are now
    rejected and counted, and the symmetric objects score 0."""
    from sixd_infer.bop import read_results, write_results
    from dataclasses import replace
    rows = [replace(r, R=np.zeros((3, 3)) if i % 2 else 1e-9 * np.eye(3))
            for i, r in enumerate(read_results(PEER[0])) if r.obj_id in (10, 11)]
    p = tmp_path / "zero_R.csv"
    write_results(p, rows)
    rep = evaluate(p, LMO, objects="10,11", max_points=300)
    assert rep["meta"]["n_estimates_not_rotation"] == len(rows) > 100
    assert all(o["add_s_01d"] == 0.0 for o in rep["objects"].values())
    assert any("not a rotation" in n for n in rep["meta"]["notes"])


def test_rotation_error_figures(root, tmp_path):
    """rot_lt30 / rot_err_median_deg: the top estimate's angle to its GT, up to discrete symmetries."""
    from sixd_infer.metrics import re_sym
    Rx40 = cv2.Rodrigues(np.array([np.radians(40.0), 0, 0]))[0]
    Rx20 = cv2.Rodrigues(np.array([np.radians(20.0), 0, 0]))[0]
    assert re_sym(Rx40, I3) == pytest.approx(40.0)
    assert re_sym(ROT_Z180, I3) == pytest.approx(180.0)
    sym = np.eye(4)
    sym[:3, :3] = ROT_Z180
    assert re_sym(ROT_Z180, I3, [sym.reshape(-1)]) == pytest.approx(0.0, abs=1e-9)
    csv_path = tmp_path / "r.csv"
    write_results(csv_path, [est(0, 1, 0.9, [0, 0, 500], Rx40), est(1, 1, 0.9, [0, 0, 500], Rx20),
                             est(1, 1, 0.8, [200, 0, 500], Rx40), est(0, 2, 0.9, [0, 0, 700], ROT_Z180 @ Rx20)])
    rep = evaluate(csv_path, root)
    o1, o2 = rep["objects"]["1"], rep["objects"]["2"]
    assert o1["rot_lt30"] == pytest.approx(100 / 3) and o1["rot_err_median_deg"] == pytest.approx(40.0)
    assert o2["rot_lt30"] == pytest.approx(50.0)         # 20 deg after the symmetry; image 1 missing
    assert rep["mean"]["rot_lt30"] == pytest.approx((100 / 3 + 50) / 2)
