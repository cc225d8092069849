"""BOP dataset reading, detections, and the results CSV (round trip, crash-safe resume)."""
import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest

from sixd_infer.bop import (RESULTS_HEADER, BopDataset, Detection, Estimate, ResultsWriter,
                            check_detections, load_camera, load_detections, load_model_points,
                            load_models_info, load_targets, progress_path, read_results,
                            subsample_points,
                            top_detections, write_results)
from sixd_infer.errors import SixdError

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
LMO = SHARED / "lmo"
PEER = sorted((SHARED / "bop_results").glob("*.csv")) if SHARED.is_dir() else []
needs_lmo = pytest.mark.skipif(not LMO.is_dir(), reason="shared LM-O data not present")

K0 = [[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]]
K1 = [[600.0, 0, 300], [0, 600.0, 250], [0, 0, 1]]


def write_json(path: Path, obj) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))
    return path


@pytest.fixture
def root(tmp_path):
    """A two-image BOP root: obj 1 (plain), 2 (discrete symmetry), 3 (continuous)."""
    import trimesh

    r = tmp_path / "ds"
    write_json(r / "camera.json", {"fx": 500.0, "fy": 510.0, "cx": 320, "cy": 240,
                                   "width": 640, "height": 480, "depth_scale": 1.0})
    sym = np.eye(4)
    sym[:2, :2] = -np.eye(2)
    write_json(r / "models" / "models_info.json", {
        "1": {"diameter": 100.0},
        "2": {"diameter": 80.0, "symmetries_discrete": [sym.reshape(-1).tolist()]},
        "3": {"diameter": 60.0, "symmetries_continuous": [{"axis": [0, 0, 1],
                                                          "offset": [0, 0, 0]}]}})
    trimesh.creation.box(extents=[40, 20, 10]).export(r / "models" / "obj_000001.ply")
    scene = r / "test" / "000001"
    (scene / "rgb").mkdir(parents=True)
    for im in (0, 1):
        cv2.imwrite(str(scene / "rgb" / f"{im:06d}.png"), np.zeros((8, 8, 3), np.uint8))
    write_json(scene / "scene_camera.json", {
        "0": {"cam_K": np.reshape(K0, -1).tolist(), "depth_scale": 1.0},
        "1": {"cam_K": np.reshape(K1, -1).tolist(), "depth_scale": 1.0}})
    write_json(scene / "scene_gt.json", {"0": [
        {"obj_id": 1, "cam_R_m2c": np.eye(3).reshape(-1).tolist(), "cam_t_m2c": [1, 2, 500]},
        {"obj_id": 2, "cam_R_m2c": np.eye(3).reshape(-1).tolist(), "cam_t_m2c": [0, 0, 600]}]})
    write_json(r / "test_targets_bop19.json", [
        {"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 1},
        {"scene_id": 1, "im_id": 0, "obj_id": 2, "inst_count": 1}])
    return r


# ----------------------------------------------------------------------------- dataset
def test_dataset_root(root):
    ds = BopDataset(root)
    assert ds.scene_ids() == [1]
    assert ds.image_ids(1) == [0, 1]
    assert ds.has_image(1, 1) and not ds.has_image(1, 7)
    assert ds.image_path(1, 0).name == "000000.png"
    np.testing.assert_array_equal(ds.K(1, 0), K0)
    np.testing.assert_array_equal(ds.K(1, 1), K1)
    np.testing.assert_array_equal(ds.camera_K, K0)
    np.testing.assert_array_equal(ds.K(1, 5), K0)  # not in scene_camera: camera.json
    gts = ds.gt(1, 0)
    assert [g.obj_id for g in gts] == [1, 2]
    np.testing.assert_array_equal(gts[0].t, [1, 2, 500])
    assert ds.gt(1, 0, obj_id=2)[0].t[2] == 600
    assert ds.has_gt(1, 0) and not ds.has_gt(1, 1) and ds.gt(1, 1) == []
    info = ds.models_info
    assert not info[1].symmetric and info[2].symmetric and info[3].symmetric
    assert info[2].symmetries_discrete[0].shape == (4, 4)
    pts = ds.model_points(1)
    assert pts.shape == (8, 3) and np.allclose(np.abs(pts).max(0), [20, 10, 5])
    assert ds.targets()[1].obj_id == 2
    with pytest.raises(SixdError, match="image 7 of scene 1 not found"):
        ds.image_path(1, 7)
    with pytest.raises(SixdError, match="obj_000002.ply"):
        ds.model_points(2)
    with pytest.raises(SixdError, match="object 9 is not in"):
        ds.object_info(9)


def test_missing_dataset_files_name_the_file(root, tmp_path):
    with pytest.raises(SixdError, match="dataset root not found"):
        BopDataset(tmp_path / "nope")
    with pytest.raises(SixdError, match="no 'test/' folder"):
        BopDataset(root / "models")
    (root / "models" / "models_info.json").unlink()
    with pytest.raises(SixdError, match=r"models_info.json not found: .*models_info.json"):
        BopDataset(root).models_info
    (root / "test" / "000001" / "scene_gt.json").write_text('{"0": [{"obj_id": 1,}]}')
    with pytest.raises(SixdError, match=r"scene_gt.json:1: invalid JSON"):
        BopDataset(root).gt(1, 0)
    (root / "test_targets_bop19.json").unlink()
    with pytest.raises(SixdError, match="pass one with --targets"):
        BopDataset(root).targets()


def test_load_camera_shapes(root, tmp_path):
    np.testing.assert_array_equal(load_camera(root / "camera.json"), K0)
    sc = root / "test" / "000001" / "scene_camera.json"
    np.testing.assert_array_equal(load_camera(sc, im_id=1), K1)
    entry = write_json(tmp_path / "one.json", {"cam_K": np.reshape(K1, -1).tolist()})
    np.testing.assert_array_equal(load_camera(entry), K1)
    nested = write_json(tmp_path / "k.json", {"K": K1, "resolution": [480, 640]})
    np.testing.assert_array_equal(load_camera(nested), K1)
    with pytest.raises(SixdError, match="intrinsics differ between images; give the image id"):
        load_camera(sc)
    with pytest.raises(SixdError, match="no entry for image 9"):
        load_camera(sc, im_id=9)
    bad = write_json(tmp_path / "bad.json", {"fx": 1})
    with pytest.raises(SixdError, match="bad.json: no intrinsics found"):
        load_camera(bad)
    neg = write_json(tmp_path / "neg.json", {"cam_K": [0, 0, 1, 0, 1, 1, 0, 0, 1]})
    with pytest.raises(SixdError, match="invalid intrinsics"):
        load_camera(neg)
    with pytest.raises(SixdError, match="camera file not found"):
        load_camera(tmp_path / "missing.json")


@needs_lmo
def test_real_lmo_root():
    ds = BopDataset(LMO)
    assert ds.scene_ids() == [2] and len(ds.image_ids(2)) == 100
    np.testing.assert_allclose(ds.K(2, 3), [[572.4114, 0, 325.2611], [0, 573.57043, 242.04899],
                                            [0, 0, 1]])
    np.testing.assert_allclose(load_camera(LMO / "camera.json"), ds.K(2, 3))
    info = load_models_info(LMO / "models" / "models_info.json")
    assert sorted(info) == [1, 5, 6, 8, 9, 10, 11, 12]
    assert sorted(o for o, i in info.items() if i.symmetric) == [10, 11]
    S = info[10].symmetries_discrete[0]
    assert S.shape == (4, 4) and np.allclose(S[3], [0, 0, 0, 1])
    assert np.allclose(S[:3, :3] @ S[:3, :3].T, np.eye(3), atol=1e-4)  # row-major rotation
    assert info[9].diameter == pytest.approx(108.999, abs=1e-3)
    targets = load_targets(LMO / "test_targets_bop19.json")
    assert len(targets) == 717 and all(ds.has_image(t.scene_id, t.im_id) for t in targets)
    assert all(ds.gt(t.scene_id, t.im_id, t.obj_id) for t in targets)
    g = ds.gt(2, 3, obj_id=1)[0]
    assert np.allclose(g.R @ g.R.T, np.eye(3), atol=2e-2)  # LM-O GT R: up to ~1e-2 off
    pts = load_model_points(LMO / "models" / "obj_000009.ply")
    assert pts.shape == (7912, 3)
    assert np.max(np.linalg.norm(pts, axis=1)) < info[9].diameter  # mm, centred
    sub = subsample_points(pts, 2000)
    assert len(sub) == 2000 and np.array_equal(sub, subsample_points(pts, 2000))
    assert np.array_equal(sub[[0, -1]], pts[[0, -1]])


# ----------------------------------------------------------------------------- detections
@needs_lmo
def test_real_detections_both_formats(tmp_path):
    path = LMO / "detections" / "cosypose-maskrcnn-pbr_lmo-test.json"
    dets = load_detections(path)
    raw = json.loads(path.read_text())
    assert sum(map(len, dets.values())) == len(raw) == 1382
    assert len(dets) == 100 and all(k[0] == 2 for k in dets)
    for v in dets.values():
        assert [d.score for d in v] == sorted((d.score for d in v), reverse=True)
    first = raw[0]
    d0 = [d for d in dets[(2, first["image_id"])] if d.score == first["score"]][0]
    assert d0.obj_id == first["category_id"] and d0.bbox == tuple(first["bbox"])
    assert d0.time == first["time"]
    # the same detections in the CDPN / GDR-Net / ZebraPose dict format
    as_dict: dict = {}
    for d in raw:
        as_dict.setdefault(f"{d['scene_id']}/{d['image_id']}", []).append(
            {"obj_id": d["category_id"], "bbox_est": d["bbox"], "score": d["score"],
             "time": d["time"]})
    assert load_detections(write_json(tmp_path / "gdr.json", as_dict)) == dets
    targets = load_targets(LMO / "test_targets_bop19.json")
    chk = check_detections(dets, targets, load_models_info(LMO / "models" / "models_info.json"))
    assert chk.unknown_images == [] and chk.unknown_objects == {}
    # independent count of targets without a detection of their object
    have = {(d["scene_id"], d["image_id"], d["category_id"]) for d in raw}
    assert len(chk.targets_without_detection) == sum(
        (t.scene_id, t.im_id, t.obj_id) not in have for t in targets)
    top = top_detections(dets, 2, 3, 9, 1)
    assert len(top) <= 1 and all(d.obj_id == 9 for d in top)


def test_detections_unknown_images_and_objects(root, tmp_path):
    targets = BopDataset(root).targets()
    dets = load_detections(write_json(tmp_path / "d.json", [
        {"scene_id": 1, "image_id": 0, "category_id": 1, "score": 0.5, "bbox": [1, 2, 3, 4]},
        {"scene_id": 1, "image_id": 0, "category_id": 1, "score": 0.9, "bbox": [5, 6, 7, 8]},
        {"scene_id": 1, "image_id": 0, "category_id": 42, "score": 0.8, "bbox": [1, 1, 1, 1]},
        {"scene_id": 1, "image_id": 77, "category_id": 1, "score": 0.8, "bbox": [1, 1, 1, 1]}]))
    assert [d.score for d in dets[(1, 0)]] == [0.9, 0.8, 0.5]
    assert top_detections(dets, 1, 0, 1, 1) == [Detection(1, (5.0, 6.0, 7.0, 8.0), 0.9, None)]
    assert len(top_detections(dets, 1, 0, 1, 5)) == 2
    assert top_detections(dets, 1, 3, 1, 1) == []
    chk = check_detections(dets, targets, known_obj_ids=[1, 2, 3])
    assert chk.unknown_images == [(1, 77)] and chk.unknown_objects == {42: 1}
    assert [t.obj_id for t in chk.targets_without_detection] == [2]
    msgs = " | ".join(chk.messages())
    assert "objects not in models_info.json: 42" in msgs and "1/77" in msgs
    assert "1 targets have no detection" in msgs
    only_other = {(3, 5): dets[(1, 0)]}
    with pytest.raises(SixdError, match="no detection lies in a target image.*3/5.*1/0"):
        check_detections(only_other, targets, source="d.json")


@pytest.mark.parametrize("content, match", [
    ([{"scene_id": 1, "image_id": 0, "category_id": 1, "score": 0.5}], r"d.json entry 0: needs a box"),
    ([{"scene_id": 1, "category_id": 1}], r"d.json entry 0: BOP'22 detections need"),
    ([{"scene_id": 1, "image_id": 0, "category_id": 1, "score": 0.5, "bbox": [1, 2]}],
     r"entry 0: bbox \[x, y, w, h\] must be 4"),
    ({"1-0": []}, r"d.json key '1-0': keys must be 'scene_id/im_id'"),
    ({"1/0": [{"obj_id": 1, "bbox_est": [1, 2, 3, 4]}]}, r"key '1/0' item 0: needs 'obj_id' and 'score'"),
    ("hello", r"d.json: detections must be"),
])
def test_malformed_detections(tmp_path, content, match):
    with pytest.raises(SixdError, match=match):
        load_detections(write_json(tmp_path / "d.json", content))


# ----------------------------------------------------------------------------- results CSV
def make_estimates(n_images=6, per_image=3, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for im in range(n_images):
        for k in range(per_image if im != 2 else 1):
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)
            w, x, y, z = q
            R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                          [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                          [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
            out.append(Estimate(2, 3 + 7 * im, [1, 5, 9][k], float(rng.uniform()), R,
                                rng.normal(0, 100, 3) + [0, 0, 900], 0.1 + im / 3))
    return out


def same(a, b):
    assert [(e.scene_id, e.im_id, e.obj_id, e.score, e.time) for e in a] == \
        [(e.scene_id, e.im_id, e.obj_id, e.score, e.time) for e in b]
    for x, y in zip(a, b):
        assert np.array_equal(x.R, y.R) and np.array_equal(x.t, y.t)


def test_csv_round_trip_exact(tmp_path):
    ests = make_estimates()
    path = tmp_path / "r.csv"
    write_results(path, ests)
    lines = path.read_text().splitlines()
    assert lines[0] == RESULTS_HEADER
    assert len(lines) == len(ests) + 1
    same(read_results(path), ests)  # repr floats round-trip bit-exactly
    # an independent parse of the file with the csv module
    rows = list(csv.DictReader(path.open()))
    assert len(rows) == len(ests)
    r0 = rows[0]
    assert np.array_equal(np.array(r0["R"].split(), float).reshape(3, 3), ests[0].R)
    assert np.array_equal(np.array(r0["t"].split(), float), ests[0].t)
    times = {}
    for r in rows:
        times.setdefault((r["scene_id"], r["im_id"]), set()).add(r["time"])
    assert all(len(v) == 1 for v in times.values())


def test_writer_time_shared_by_image_rows(tmp_path):
    ests = make_estimates(n_images=1)
    with ResultsWriter(tmp_path / "r.csv") as w:
        w.write_image(2, 3, ests, time=1.25)
        with pytest.raises(SixdError, match="already in the results"):
            w.write_image(2, 3, ests)
        mixed = [ests[0], Estimate(2, 10, 1, 0.5, np.eye(3), np.zeros(3), 9.0),
                 Estimate(2, 10, 5, 0.5, np.eye(3), np.zeros(3), 8.0)]
        with pytest.raises(SixdError, match="different times"):
            w.write_image(2, 10, mixed[1:])
        with pytest.raises(SixdError, match="passed for image 2/10"):
            w.write_image(2, 10, mixed, time=1.0)
        w.write_image(2, 11, [])  # an image without estimates writes nothing
    got = read_results(tmp_path / "r.csv")
    assert [e.time for e in got] == [1.25] * len(ests)


def test_writer_refuses_to_clobber(tmp_path):
    path = tmp_path / "r.csv"
    write_results(path, make_estimates(n_images=2))
    before = path.read_bytes()
    with pytest.raises(SixdError, match="exists; pass --resume"):
        ResultsWriter(path)
    assert path.read_bytes() == before
    ResultsWriter(path, overwrite=True).close()
    assert path.read_text() == RESULTS_HEADER + "\n"
    with pytest.raises(SixdError, match="folder of results file does not exist"):
        ResultsWriter(tmp_path / "no" / "r.csv")


def run_resumable(path: Path, ests, resume: bool):
    """What the `sixd bop` loop does: skip done images, write the others image by image."""
    groups: dict = {}
    for e in ests:
        groups.setdefault((e.scene_id, e.im_id), []).append(e)
    with ResultsWriter(path, resume=resume) as w:
        done_before = set(w.done)
        for key, rows in groups.items():
            if key not in w.done:
                w.write_image(*key, rows)
    return done_before


def cut_points(data: bytes) -> list[int]:
    """Every 4th byte, and every byte within 2 of a field or line end (where cuts are subtle)."""
    near = {i + d for i, c in enumerate(data) if c in b",\n" for d in range(-2, 3)}
    return sorted(({*range(0, len(data) + 1, 4), len(data)} | near) & set(range(len(data) + 1)))


def full_run_with_journal(tmp_path, ests):
    """The bytes of a complete run and its journal lines [(text, end_byte)]."""
    ref = tmp_path / "ref.csv"
    run_resumable(ref, ests, resume=False)
    journal = progress_path(ref).read_text().splitlines(keepends=True)
    assert journal[0].strip() == "sixd-results-progress v1"
    entries = [(ln, int(ln.split()[3])) for ln in journal[1:]]
    return ref.read_bytes(), journal[0], entries


def test_resume_after_cut_anywhere(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "fsync", lambda fd: None)  # thousands of runs; the cut is simulated
    ests = make_estimates(n_images=3, per_image=2)
    data, magic, entries = full_run_with_journal(tmp_path, ests)
    path = tmp_path / "r.csv"
    for cut in cut_points(data):
        finished = [ln for ln, end in entries if end <= cut]
        # the journal as a kill leaves it: all finished images, or all but the last one (killed
        # between the CSV fsync and the journal write)
        for journal in (finished, finished[:-1]):
            path.write_bytes(data[:cut])
            progress_path(path).write_text(magic + "".join(journal))
            run_resumable(path, ests, resume=True)
            assert path.read_bytes() == data, f"cut at byte {cut}, {len(journal)} journaled"


def test_resume_without_journal_cut_inside_lines(tmp_path, monkeypatch):
    """A file with no journal (from elsewhere, or after finish): cut at any byte that is not a
    line end inside an image; text after the last newline and its image's rows are redone."""
    monkeypatch.setattr(os, "fsync", lambda fd: None)
    ests = make_estimates(n_images=3, per_image=2)
    data, _, entries = full_run_with_journal(tmp_path, ests)
    image_ends = {end for _, end in entries}
    path = tmp_path / "r.csv"
    for cut in cut_points(data):
        if data[:cut].endswith(b"\n") and cut not in image_ends and cut > len(RESULTS_HEADER) + 1:
            continue  # a clean line end inside an image: only the journal can tell
        path.write_bytes(data[:cut])
        progress_path(path).unlink(missing_ok=True)
        run_resumable(path, ests, resume=True)
        assert path.read_bytes() == data, f"cut at byte {cut}"


def test_resume_skips_done_images_without_rows(tmp_path):
    path = tmp_path / "r.csv"
    with ResultsWriter(path) as w:
        w.write_image(2, 3, make_estimates(n_images=1))
        w.write_image(2, 4, [])  # no detection: no row, but done
    with ResultsWriter(path, resume=True) as w:
        assert w.done == {(2, 3), (2, 4)} and w.repaired is None
        w.write_image(2, 5, [])
        w.finish()
    assert not progress_path(path).exists()
    with ResultsWriter(path, resume=True) as w:  # no journal any more: images with rows
        assert w.done == {(2, 3)}


def test_resume_reports_done_and_repair(tmp_path):
    ests = make_estimates(n_images=4, per_image=3)
    full = tmp_path / "full.csv"
    write_results(full, ests)
    lines = full.read_text().splitlines(keepends=True)
    path = tmp_path / "r.csv"
    # images 0, 1 complete; image 2 has 1 row (complete), image 3 has 1.5 of 3 rows
    path.write_text("".join(lines[:1 + 3 + 3 + 1 + 1]) + lines[9][:20])
    w = ResultsWriter(path, resume=True)
    assert w.done == {(2, 3), (2, 10), (2, 17)}
    assert w.n_rows_existing == 7
    assert "half-written" in w.repaired and "2/24 will be redone" in w.repaired
    assert "1 earlier rows" in w.repaired
    w.close()
    assert path.read_text() == "".join(lines[:8])


def test_resume_refuses_malformed_middle_row(tmp_path):
    path = tmp_path / "r.csv"
    write_results(path, make_estimates(n_images=3))
    lines = path.read_text().splitlines(keepends=True)
    lines[2] = "2,3,5,0.5,1 0 0 0 1 0 0 0,0 0 1,0.1\n"  # R has 8 values
    path.write_text("".join(lines))
    before = path.read_bytes()
    with pytest.raises(SixdError, match=r"r.csv:3: malformed results row: R needs 9"):
        ResultsWriter(path, resume=True)
    assert path.read_bytes() == before  # no result lost


@pytest.mark.parametrize("row, match", [
    ("2,3,5,0.5,1 0 0 0 1 0 0 0 1,0 0 1", "expected 7 comma-separated fields"),
    ("2,3,duck,0.5,1 0 0 0 1 0 0 0 1,0 0 1,0.1", "non-numeric field"),
    ("2,3,5,0.5,1 0 0 0 1 0 0 0 1,0 0,0.1", "R needs 9 values and t 3"),
    ("2,3,5,nan,1 0 0 0 1 0 0 0 1,0 0 1,0.1", "non-finite"),
    ("2,3,9,0.5,1 0 0 0 1 0 0 0 1,0 0 1,0.2", "time 0.2 differs from 0.1 on line 2"),
])
def test_malformed_results_row_names_file_and_line(tmp_path, row, match):
    path = tmp_path / "bad.csv"
    path.write_text(RESULTS_HEADER + "\n2,3,1,0.9,1 0 0 0 1 0 0 0 1,0 0 1,0.1\n" + row + "\n")
    with pytest.raises(SixdError, match=rf"bad.csv:3: .*{match}"):
        read_results(path)


def test_bad_header_and_missing_file(tmp_path):
    path = tmp_path / "h.csv"
    path.write_text("scene,im,obj\n")
    with pytest.raises(SixdError, match=r"h.csv:1: expected the header"):
        read_results(path)
    with pytest.raises(SixdError, match="results file not found"):
        read_results(tmp_path / "none.csv")


def test_killed_process_then_resume(tmp_path):
    """A real writer process killed with SIGKILL mid-run, then resumed: every row exactly once."""
    ests = make_estimates(n_images=40, per_image=3, seed=5)
    ref = tmp_path / "ref.csv"
    write_results(ref, ests)
    path = tmp_path / "r.csv"
    script = textwrap.dedent(f"""
        import sys, time
        sys.path[:0] = {sys.path!r}
        from sixd_infer.bop import ResultsWriter, read_results
        ests = read_results({str(ref)!r})
        groups = {{}}
        for e in ests:
            groups.setdefault((e.scene_id, e.im_id), []).append(e)
        with ResultsWriter({str(path)!r}, resume=True) as w:
            for key, rows in groups.items():
                if key not in w.done:
                    w.write_image(*key, rows)
                    print(len(w.done), flush=True)
                    time.sleep(0.01)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    for _ in range(8):  # let it write a few images, then kill it
        proc.stdout.readline()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = read_results(path)
    assert 0 < len(partial) < len(ests)
    subprocess.run([sys.executable, "-c", script], check=True, stdout=subprocess.DEVNULL,
                   timeout=60)
    assert path.read_bytes() == ref.read_bytes()


@pytest.mark.skipif(not PEER, reason="shared peer results not present")
def test_real_peer_results_parse():
    ests = read_results(PEER[0])
    assert len(ests) == 1645
    assert {e.scene_id for e in ests} == {2}
    assert len({e.im_id for e in ests}) == 200
    assert {e.obj_id for e in ests} <= {1, 5, 6, 8, 9, 10, 11, 12}
    for e in ests:
        assert np.allclose(e.R @ e.R.T, np.eye(3), atol=1e-4)
        assert np.linalg.det(e.R) == pytest.approx(1, abs=1e-4)
    assert 300 < np.median([e.t[2] for e in ests]) < 2000  # mm
    first = ests[0]
    assert (first.im_id, first.obj_id) == (96, 6)
    assert first.t[0] == pytest.approx(340.72003173828125)
    assert first.time == pytest.approx(37.42189549255371)
