"""Shared fixtures: paths to ../shared/data, and a tiny synthetic dataset -> trained run -> bundle chain."""
from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
LMO = SHARED / "lmo"


@pytest.fixture(scope="session")
def lmo_root() -> Path:
    if not (LMO / "models" / "obj_000009.ply").is_file():
        pytest.skip(f"real LM-O data not found at {LMO}")
    return LMO


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory, lmo_root) -> Path:
    """8 synthetic BOP images of the duck (numpy renderer: no system packages needed)."""
    pytest.importorskip("torch")
    from sixd_models.synth import generate
    out = tmp_path_factory.mktemp("tiny_data")
    generate(lmo_root / "models", [9], 8, out, seed=3, backend="numpy", n_distractors=(0, 1))
    return out


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory, tiny_data, lmo_root) -> Path:
    """A tiny config trained for a few iterations of both stages."""
    from dataclasses import replace

    from sixd_models.datasets import object_meta
    from sixd_models import train as tr
    from sixd_models.config import PRESETS, TrainConfig
    from sixd_models.keypoints import surface_keypoints
    from sixd_models.render import load_mesh

    cfg = PRESETS["tiny"]
    tc = replace(TrainConfig(), batch_size=4, stage1_iters=4, stage2_iters=3, checkpoint_every=2, log_every=1,
                 min_visib_fract=0.0)
    run = tmp_path_factory.mktemp("tiny_run")
    meta = object_meta(lmo_root / "models", 9)
    mesh = load_mesh(lmo_root / "models" / "obj_000009.ply")
    kp = surface_keypoints(mesh.vertices, mesh.faces, cfg.n_keypoints, n_surface=2000)
    tr.stage1(run, [tiny_data], 9, kp, cfg, tc, meta)
    tr.stage2(run, [tiny_data], tc)
    return run


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory, tiny_run) -> Path:
    from sixd_export.onnx_export import export_bundle
    out = tmp_path_factory.mktemp("bundles") / "duck_tiny"
    export_bundle(tiny_run / "stage2.pt", out)
    return out
