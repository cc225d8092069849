"""The benchmark scripts that rebuild data and runs (benchmarks/*.sh): they parse, and a call
without its arguments prints the usage and exits 2 rather than starting work with empty paths."""
import subprocess
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
SCRIPTS = sorted(BENCH.glob("*.sh"))


def test_there_are_scripts():
    assert {p.name for p in SCRIPTS} >= {"make_data.sh", "train_lite2.sh", "device_train.sh"}


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_script_parses(script):
    r = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("name,args", [("make_data.sh", []), ("make_data.sh", ["nonsense", "/tmp"]),
                                       ("train_lite2.sh", []), ("train_lite2.sh", ["nonsense"]),
                                       ("train_lite2.sh", ["snap"]), ("train_lite2.sh", ["bundle"]),
                                       ("train_lite2.sh", ["rule", "TAG"]), ("train_lite2.sh", ["full", "TAG"])])
def test_script_without_its_arguments_prints_usage_and_exits_2(name, args, tmp_path):
    r = subprocess.run(["bash", str(BENCH / name), *args], capture_output=True, text=True,
                       env={"PATH": "/usr/bin:/bin", "RUN": str(tmp_path / "run")})
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "usage" in (r.stdout + r.stderr)


def test_make_data_study_lists_the_detail_renders(tmp_path):
    """DRY=1 prints each sixd synth command: td_test is tt_test's recipe and seed with detail on every
    target, thd is thl's three scenes (seeds 161, 173, 163) with detail on half of them."""
    (tmp_path / "bg").mkdir()
    (tmp_path / "meshes").mkdir()
    r = subprocess.run(["bash", str(BENCH / "make_data.sh"), "study", str(tmp_path)], capture_output=True, text=True,
                       env={"PATH": "/usr/bin:/bin", "DRY": "1"})
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    td = [x for x in lines if f"{tmp_path}/td_test " in x]
    assert len(td) == 1 and "--split test --n 300 --seed 779 --detail 1.0" in td[0]
    thd = [x for x in lines if f"{tmp_path}/thd " in x]
    assert [x.split("--seed ")[1].split()[0] for x in thd] == ["161", "173", "163"]
    assert all("--harsh-light 0.5 --detail 0.5" in x for x in thd)
