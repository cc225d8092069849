"""The meshes a bundle's edge refinement uses (sixd_infer.edges): each object's CAD model decimated
to a few thousand faces (quadric decimation, Garland & Heckbert SIGGRAPH 1997, by the
fast-simplification package), saved as edges_obj_XXXXXX.npz (vertices float32 mm, faces int32) in
the bundle; the record they get in the manifest's `edges` (with their sha256) is written by
sixd_infer.bundle.configure_bundle.

    rec = write_edge_models(bundle_dir, models_dir, faces=3000)
    configure_bundle(bundle_dir, edges=rec)                 # what `sixd configure --edge-models` runs
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from sixd_infer.bundle import load_bundle
from sixd_infer.edges import FIRST_RADIUS, ITERATIONS, EdgeModel
from sixd_infer.errors import SixdError

FACES = 3000


def decimate(vertices: np.ndarray, faces: np.ndarray, n_faces: int = FACES):
    """A mesh (V,3) mm, (F,3) -> (vertices (V',3), faces (F',3)) with about n_faces faces (the mesh
    itself when it has no more)."""
    try:
        import fast_simplification
    except ImportError:
        raise SixdError("--edge-models needs the fast-simplification package: pip install fast-simplification "
                        "(or the `train` extra)") from None
    import trimesh
    v, f = np.asarray(vertices, np.float32), np.asarray(faces, np.int64)
    if len(f) > n_faces:
        v2, f2 = fast_simplification.simplify(v, f, target_reduction=1.0 - n_faces / len(f))
        mesh = trimesh.Trimesh(v2, f2, process=True)        # merges duplicate vertices, drops degenerate faces
        v2, f2 = np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int64)
    else:
        v2, f2 = v, f
    return v2, f2


def read_model(path: Path):
    """vertices (V,3) mm and faces (F,3) of a BOP model file."""
    import trimesh
    try:
        m = trimesh.load(path, process=False, force="mesh")
    except Exception as e:  # trimesh raises many kinds on a bad file
        raise SixdError(f"model {path}: cannot read it as a mesh ({e.__class__.__name__})") from None
    if not hasattr(m, "faces") or len(m.faces) < 4:
        raise SixdError(f"model {path}: no triangle mesh in it")
    return np.asarray(m.vertices), np.asarray(m.faces)


def write_edge_models(bundle: Path | str, models_dir: Path | str, faces: int = FACES,
                      iterations: int = ITERATIONS, first_radius: float = FIRST_RADIUS) -> dict:
    """Write each object's decimated mesh into the bundle; -> the manifest's `edges` record for them
    (without `refine`; bundle.check_edges). models_dir holds obj_XXXXXX.ply (BOP, mm)."""
    bundle, models_dir = Path(bundle), Path(models_dir)
    b = load_bundle(bundle)
    if not 100 <= int(faces) <= 200_000:
        raise SixdError(f"--edge-faces {faces}: give 100 to 200000 faces")
    models = {}
    for o in b.manifest.objects:
        src = models_dir / f"obj_{o.obj_id:06d}.ply"
        if not src.is_file():
            raise SixdError(f"no model {src} for {o.obj_name}: give --edge-models the BOP models folder "
                            "(obj_XXXXXX.ply in mm)")
        v, f = decimate(*read_model(src), n_faces=int(faces))
        EdgeModel.from_mesh(v, f)                              # checks the mesh
        name = f"edges_obj_{o.obj_id:06d}.npz"
        np.savez_compressed(bundle / name, vertices=v.astype(np.float32), faces=f.astype(np.int32))
        models[str(o.obj_id)] = {"file": name, "sha256": hashlib.sha256((bundle / name).read_bytes()).hexdigest(),
                                 "faces": int(len(f))}
    return {"iterations": int(iterations), "first_radius": float(first_radius), "models": models,
            "source": f"{models_dir.name}/obj_XXXXXX.ply, quadric decimation to {faces} faces (fast-simplification)"}
