"""benchmarks/measure_accuracy.py: the manifest's accuracy record, checked against the commands it names."""
from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "sixd_infer" / "bundles" / "lmo8"


@pytest.fixture(scope="module")
def split(tmp_path_factory, lmo_root):
    """3 rendered test images of the duck and the eggbox with GT-box and GT-mask detections."""
    pytest.importorskip("torch")
    from sixd_models.synth import generate, write_test_files
    out = tmp_path_factory.mktemp("acc_split")
    generate(lmo_root / "models", [9, 10], 3, out, seed=21, backend="numpy", split="test", n_distractors=(0, 0),
             objects_per_image=(2, 2), dist_range_mm=(600.0, 800.0))
    write_test_files(out, lmo_root / "models")
    return out


def _cli(cmd: str) -> None:
    args = shlex.split(cmd)
    assert args[0] == "sixd"
    r = subprocess.run([sys.executable, "-c", "from sixd_cli.main import app; app()", *args[1:]],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr


def test_the_record_holds_the_default_path_and_each_command_gives_its_figure(split, tmp_path):
    out = tmp_path / "acc.json"
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / "measure_accuracy.py"), str(SHIPPED),
                        "--synthetic", str(split), "--real", str(split), "--out", str(out),
                        "--real-detections", str(split / "detections_gt_masks.json"),
                        "--translations", "size_head"], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    acc = json.loads(out.read_text())
    assert {n for n in acc if "heatmap" in acc[n]["synthetic"]} == {"duck", "eggbox"}   # the objects with targets
    rec = acc["duck"]["real_lmo"]
    # the network's own poses: the shipped bundle refines by default, so its record says --no-refine
    assert "--no-refine" in rec["command"] and "--translation size_head" in rec["command"]
    assert rec["edges"]["command"].endswith(f"--dataset {split}") and "--no-masks" in rec["edges"]["command"]
    assert "detections_gt_masks.json" in acc["duck"]["synthetic"]["edges_masks"]["command"]
    # every figure is what its own command gives through the public CLI
    for key, mode in (("edges_masks", "diffusion"), ("heatmap", "heatmap")):
        r = acc["duck"]["synthetic"]
        cmd = r[key]["command"] if key != "heatmap" else r["command"]
        cmd = cmd.replace("[--no-diffusion|--diffusion]", "--no-diffusion")
        bop, ev = (c.strip() for c in cmd.split(";"))
        csv = tmp_path / f"{key}.csv"
        _cli(re.sub(r"--out \S+", f"--out {csv}", bop))
        _cli(re.sub(r"sixd eval \S+", f"sixd eval {csv}", ev) + f" --json {tmp_path / key}.json")
        got = json.loads((tmp_path / f"{key}.json").read_text())["objects"]
        duck = next(o for o in got.values() if o["name"] == "duck")
        want = r[key][mode] if key != "heatmap" else r["heatmap"]
        assert duck["add_s_01d"] == pytest.approx(want["add_s_01d"]) and duck["auc_add_s"] == pytest.approx(want["auc_add_s"])
