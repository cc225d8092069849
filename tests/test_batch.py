"""`sixd bop` over the real LM-O photographs with a tiny bundle: rows, resume, summary."""
import numpy as np
import pytest
from typer.testing import CliRunner

from sixd_infer.bop.batch import run_bop
from sixd_infer.bop import read_results


@pytest.fixture(scope="module")
def dets(lmo_root):
    return lmo_root / "detections" / "cosypose-maskrcnn-pbr_lmo-test.json"


def test_run_limit_then_resume_every_row_once(tiny_bundle, lmo_root, dets, tmp_path):
    out = tmp_path / "r.csv"
    s1 = run_bop(lmo_root, dets, out, objects="duck", model_dir=tiny_bundle.parent, limit=2, steps=2, samples=2)
    assert s1.n_images == 2 and s1.n_targets == 2
    rows1 = read_results(out)
    assert len(rows1) == s1.n_estimates
    assert len({(r.scene_id, r.im_id) for r in rows1}) <= 2
    s2 = run_bop(lmo_root, dets, out, objects="duck", model_dir=tiny_bundle.parent, limit=4, resume=True, steps=2,
                 samples=2)
    assert s2.n_images_resumed == 2 and s2.n_images == 2
    rows2 = read_results(out)
    keys = [(r.scene_id, r.im_id, r.obj_id) for r in rows2]
    assert len(keys) == len(set(keys)) == s1.n_estimates + s2.n_estimates
    assert [(r.scene_id, r.im_id, r.score) for r in rows2[:len(rows1)]] == \
        [(r.scene_id, r.im_id, r.score) for r in rows1]            # the first run's rows kept as they were
    for r in rows2:
        assert r.obj_id == 9 and r.time > 0


def test_existing_file_without_resume_is_refused(tiny_bundle, lmo_root, dets, tmp_path):
    from sixd_infer.errors import SixdError
    out = tmp_path / "r.csv"
    run_bop(lmo_root, dets, out, objects="duck", model_dir=tiny_bundle.parent, limit=1, steps=1, samples=1)
    before = out.read_text()
    with pytest.raises(SixdError, match="--resume"):
        run_bop(lmo_root, dets, out, objects="duck", model_dir=tiny_bundle.parent, limit=1)
    assert out.read_text() == before                       # finished results are never lost


def test_cli_bop_then_eval(tiny_bundle, lmo_root, dets, tmp_path):
    from sixd_cli.main import app
    r = CliRunner().invoke(app, ["bop", str(lmo_root), "--detections", str(dets), "--out", str(tmp_path / "r.csv"),
                                 "--objects", "duck", "--model-dir", str(tiny_bundle.parent), "--limit", "2",
                                 "--no-diffusion", "--vis", str(tmp_path / "vis")])
    assert r.exit_code == 0, r.output
    assert "no detection" in r.output and "pnp" in r.output
    r2 = CliRunner().invoke(app, ["eval", str(tmp_path / "r.csv"), "--dataset", str(lmo_root), "--objects", "duck",
                                  "--json", str(tmp_path / "e.json")])
    assert r2.exit_code == 0, r2.output
    import json
    e = json.loads((tmp_path / "e.json").read_text())
    d = e["objects"]["9"]
    from sixd_infer.bop import BopDataset
    assert d["n_targets"] == sum(t.inst_count for t in BopDataset(lmo_root).targets() if t.obj_id == 9) == 92
    assert d["add_s_01d"] == pytest.approx(100.0 * d["n_correct"] / d["n_targets"])


def test_bad_switch_is_an_error_not_a_run_of_failed_poses(tiny_bundle, lmo_root, dets, tmp_path):
    from sixd_infer.errors import SixdError
    with pytest.raises(SixdError, match="--steps"):
        run_bop(lmo_root, dets, tmp_path / "r.csv", objects="duck", model_dir=tiny_bundle.parent, limit=1, steps=0)
    for kw, flag in (({"seed": -1}, "--seed"), ({"samples": 10 ** 6}, "--samples"), ({"steps": 10 ** 5}, "--steps")):
        with pytest.raises(SixdError, match=flag):
            run_bop(lmo_root, dets, tmp_path / "r.csv", objects="duck", model_dir=tiny_bundle.parent, limit=1, **kw)
    assert not (tmp_path / "r.csv").exists()              # no header-only file left behind


def test_views_reach_the_estimates_and_the_settings(tiny_bundle, lmo_root, dets, tmp_path):
    """--views 3 changes the poses of the heatmap path (the shipped lmo8) and is part of the run's settings
    (a resume with another --views is refused); a bad --views fails before any row is written."""
    from sixd_infer.errors import SixdError
    kw = dict(objects="holepuncher", limit=1, diffusion=False)
    run_bop(lmo_root, dets, tmp_path / "v1.csv", views=1, **kw)
    run_bop(lmo_root, dets, tmp_path / "v3.csv", views=3, **kw)
    r1, r3 = read_results(tmp_path / "v1.csv"), read_results(tmp_path / "v3.csv")
    assert r1 and len(r1) == len(r3) and any(abs(a.t - b.t).max() > 1e-3 for a, b in zip(r1, r3))
    with pytest.raises(SixdError, match="other settings.*views"):
        run_bop(lmo_root, dets, tmp_path / "v3.csv", views=7, resume=True, **{**kw, "limit": 2})
    with pytest.raises(SixdError, match="views must be one of"):
        run_bop(lmo_root, dets, tmp_path / "d.csv", objects="duck", model_dir=tiny_bundle.parent, limit=1,
                diffusion=True, views=5)
    assert not (tmp_path / "d.csv").exists()


def test_shipped_bundle_through_sixd_bop_gives_poses_that_match_the_ground_truth(lmo_root, dets, tmp_path):
    """The public path end to end on real photographs: the shipped bundle's holepuncher (ADD:
    asymmetric, so a transposed R cannot pass) through run_bop, rows checked against the GT poses by
    sixd eval; a dropped --diffusion changes no row."""
    from sixd_infer.bop.evaluate import evaluate
    out_h, out_d = tmp_path / "h.csv", tmp_path / "d.csv"
    from sixd_infer.bop import BopDataset
    from sixd_infer.pnp import rotation_error_deg
    run_bop(lmo_root, dets, out_h, objects="holepuncher", diffusion=False)
    rep = evaluate(out_h, lmo_root, objects="holepuncher")["objects"]["12"]
    assert rep["n_correct"] >= 6, rep              # measured 9 of 100 (a transposed R: 0)
    ds = BopDataset(lmo_root)
    err = []
    for r in read_results(out_h):
        g = min(ds.gt(r.scene_id, r.im_id, 12), key=lambda g: np.linalg.norm(g.t - r.t))
        err.append(rotation_error_deg(r.R, g.R))
    assert np.median(err) < 45.0, np.median(err)   # measured 26.6 deg over every row (a transposed R: 78.5)
    run_bop(lmo_root, dets, out_d, objects="holepuncher", limit=3, diffusion=True, samples=2, steps=2)
    rows_h = {(r.scene_id, r.im_id): r for r in read_results(out_h)}
    rows_d = read_results(out_d)
    assert rows_d and any(abs(rows_h[(r.scene_id, r.im_id)].t - r.t).max() > 1e-3 for r in rows_d)


def test_an_unreadable_image_is_skipped_with_a_note(tiny_bundle, lmo_root, dets, tmp_path):
    import shutil
    root = tmp_path / "lmo"
    shutil.copytree(lmo_root, root, ignore=shutil.ignore_patterns("*.ply"))
    for ply in (lmo_root / "models").glob("*.ply"):
        (root / "models" / ply.name).symlink_to(ply)
    first = sorted((root / "test" / "000002" / "rgb").glob("*.png"))[0]
    first.write_bytes(b"broken")
    s = run_bop(root, dets, tmp_path / "r.csv", objects="duck", model_dir=tiny_bundle.parent, limit=2,
                diffusion=False)
    assert s.n_unreadable == 1 and s.n_images == 1 and any("cannot read image" in m for m in s.messages)


def test_resume_with_other_settings_is_refused_and_a_second_writer_is_locked_out(tiny_bundle, lmo_root, dets, tmp_path):
    from sixd_infer.bop import ResultsWriter
    from sixd_infer.errors import SixdError
    out = tmp_path / "r.csv"
    run_bop(lmo_root, dets, out, objects="duck", model_dir=tiny_bundle.parent, limit=1, diffusion=False)
    before = out.read_text()
    with pytest.raises(SixdError, match="other settings.*diffusion"):
        run_bop(lmo_root, dets, out, objects="duck", model_dir=tiny_bundle.parent, limit=2, resume=True,
                diffusion=True, steps=1, samples=1)
    other = tmp_path / "dets.json"
    other.write_text("[]")
    with pytest.raises(SixdError, match="detections_sha256"):
        run_bop(lmo_root, other, out, objects="duck", model_dir=tiny_bundle.parent, limit=2, resume=True,
                diffusion=False)
    assert out.read_text() == before                        # nothing lost, nothing mixed in
    s = run_bop(lmo_root, dets, out, objects="duck", model_dir=tiny_bundle.parent, limit=2, resume=True,
                diffusion=False)
    assert s.n_images_resumed == 1 and s.n_images == 1
    w1 = ResultsWriter(tmp_path / "x.csv")
    with pytest.raises(SixdError, match="another run is writing x.csv"):
        ResultsWriter(tmp_path / "x.csv", resume=True)
    w1.close()
    ResultsWriter(tmp_path / "x.csv", resume=True).close()  # free again once the first run closed


def test_a_pose_failing_pnp_checks_is_written_last_with_a_near_zero_score_unless_dropped(lmo_root, dets, tmp_path):
    """BOP counts a missing estimate as wrong, so a failed pose is written (scored below every checked
    one); --drop-failed writes only the checked ones, and those rows are the same in both files."""
    keep, drop = tmp_path / "k.csv", tmp_path / "d.csv"
    kw = dict(objects="can,driller,holepuncher", limit=10, diffusion=False)      # the shipped bundle
    s = run_bop(lmo_root, dets, keep, **kw)
    s_d = run_bop(lmo_root, dets, drop, drop_failed=True, **kw)
    assert s.n_failed == s_d.n_failed > 0 and s.n_failed_written > 0 and s_d.n_failed_written == 0
    rows_k, rows_d = read_results(keep), read_results(drop)
    assert len(rows_k) == s.n_estimates == len(rows_d) + s.n_failed_written
    kept = {(r.scene_id, r.im_id, r.obj_id): r for r in rows_k}
    assert all(np.allclose(kept[(r.scene_id, r.im_id, r.obj_id)].t, r.t) for r in rows_d)
    failed = [r for k, r in kept.items() if k not in {(r.scene_id, r.im_id, r.obj_id) for r in rows_d}]
    assert len(failed) == s.n_failed_written
    assert rows_d and max(r.score for r in failed) < min(r.score for r in rows_d)
    for r in failed:                                   # a real estimate: a rotation, in front of the camera
        assert r.score <= 1e-6 and r.t[2] > 0 and np.allclose(r.R @ r.R.T, np.eye(3), atol=1e-5)
