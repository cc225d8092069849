"""A bundle's ONNX graphs back into torch modules: the inverse of onnx_export and detector_export, so
that training can start again from a shipped bundle when the run's checkpoints are gone
(`sixd train … --init-from BUNDLE_DIR`, `sixd train-detector … --init-from DETECTOR_DIR`).

The exporter folds each BatchNorm into the convolution before it and writes the head's transposed
convolutions as sub-pixel convolutions (graph_rewrite.phase_deconv); the folded tensors keep no
torch names. The correspondence is found by exporting the same architecture once with tagged
weights (random values, every BatchNorm the identity) and matching each graph tensor to the torch
tensor it came from: equal, transposed, phase-rearranged (phase_weights) or tiled four times (a
sub-pixel bias). The bundle's tensors then go back through the inverse maps, and each BatchNorm
becomes the identity plus the folded bias: the modules compute what the graphs compute (checked by
onnx_export.parity). `sixd_models.train.recalibrate_batchnorm` then gives those BatchNorms running
statistics from training data (the same function in eval mode), so that training mode's batch
statistics start where the running ones are.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import torch

from sixd_infer.bundle import GRAPHS, read_detector_manifest, read_manifest
from sixd_infer.errors import SixdError
from sixd_models.config import config_from_dict
from sixd_models.networks import build

from .graph_rewrite import PHASES, TAPS, phase_weights
from .onnx_export import PARITY_TOL, parity, write_graphs

_RTOL, _ATOL = 1e-4, 1e-6


def _is_bn(m) -> bool:
    return isinstance(m, torch.nn.modules.batchnorm._BatchNorm)


def _tag(modules, seed: int = 0) -> None:
    """Distinct random values in every parameter; BatchNorms the identity with a random bias
    (weight 1, running mean 0, running variance 1 - eps), so that folding leaves conv weights as
    they are and makes the BN bias the conv bias."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for mod in modules:
            for m in mod.modules():
                if _is_bn(m):
                    m.weight.fill_(1.0)
                    m.bias.copy_(torch.randn(m.bias.shape, generator=g) * 0.1)
                    m.running_mean.zero_()
                    m.running_var.fill_(1.0 - m.eps)
                    continue
                for p in m.parameters(recurse=False):
                    p.copy_(torch.randn(p.shape, generator=g) * 0.05)


def _forms(name: str, t: np.ndarray, deconv: set[str]) -> list[tuple[str, np.ndarray]]:
    """The ways a torch tensor can appear in an exported graph: (form, array)."""
    out = [("same", t)]
    if t.ndim == 2:
        out.append(("T", t.T))
    if name in deconv:
        out.append(("phase", phase_weights(t.astype(np.float64), np.ones(t.shape[1])).astype(np.float32)))
    if t.ndim == 1:
        out.append(("tile4", np.tile(t, 4)))
    return out


def _invert(form: str, a: np.ndarray, shape: tuple) -> np.ndarray:
    """The torch tensor (shape) whose `form` in a graph is a."""
    if form == "same":
        return a
    if form == "T":
        return a.T
    if form == "tile4":
        return a[: shape[0]]
    if form == "reshape":
        return a.reshape(shape)
    # phase: (4O,C,2,2) blocks -> (C,O,4,4)
    c, o = shape[0], shape[1]
    w = np.zeros(shape, np.float32)
    for i, (pa, pb) in enumerate(PHASES):
        blk = a[i * o:(i + 1) * o].transpose(1, 0, 2, 3)                 # (C,O,2,2)
        for r, kr in enumerate(TAPS[pa]):
            for s, ks in enumerate(TAPS[pb]):
                w[:, :, kr, ks] = blk[:, :, r, s]
    return w


def _graph_arrays(path: Path) -> list[tuple[str, np.ndarray]]:
    """The graph's initializers [(name, array)] in the order the nodes first use them (the torch
    exporter's names carry a process-wide counter, so only this order is stable between exports)."""
    import onnx
    from onnx import numpy_helper
    g = onnx.load(str(path)).graph
    inits = {i.name: i for i in g.initializer}
    order = list(dict.fromkeys(x for n in g.node for x in n.input if x in inits))
    order += [k for k in inits if k not in order]
    return [(k, numpy_helper.to_array(inits[k])) for k in order]


def correspondence(modules: dict, write) -> dict[str, dict[int, tuple[tuple, str, str]]]:
    """{graph: {position of a graph tensor (_graph_arrays order): (its shape, torch key, form)}} for
    these modules (their weights are overwritten with tags), from one export: write(folder) ->
    {graph: path}. Torch keys are '<modules key>.<state key>'."""
    _tag(modules.values())
    cands: dict[tuple, list] = {}
    for pre, mod in modules.items():
        deconv = {f"{n}.weight" for n, m in mod.named_modules() if isinstance(m, torch.nn.ConvTranspose2d)}
        for k, v in mod.state_dict().items():
            v = v.detach().numpy()
            if not np.issubdtype(v.dtype, np.floating) or v.size < 2:
                continue
            for form, arr in _forms(k, v, deconv):
                cands.setdefault(arr.shape, []).append((f"{pre}.{k}", form, arr))
    flat: dict[int, list] = {}
    for k, form, arr in (c for v in cands.values() for c in v):
        if form == "same":
            flat.setdefault(arr.size, []).append((k, form, arr.ravel()))
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for g, path in write(Path(tmp)).items():
            out[g] = {}
            for pos, (_, a) in enumerate(_graph_arrays(path)):
                hits = [(k, f) for k, f, arr in cands.get(a.shape, [])
                        if arr.dtype == a.dtype and np.allclose(a, arr, rtol=_RTOL, atol=_ATOL)]
                if not hits:                    # a reshape folded into a constant (the per-object head bias)
                    hits = [(k, "reshape") for k, f, arr in flat.get(a.size, [])
                            if arr.dtype == a.dtype and np.allclose(a.ravel(), arr, rtol=_RTOL, atol=_ATOL)]
                if len({k for k, _ in hits}) == 1:
                    out[g][pos] = (a.shape, *hits[0])
    return out


def import_weights(where: Path, modules: dict, write, graphs: dict[str, Path]) -> None:
    """Load into modules (eval mode) the weights of the exported graphs {graph: path} that write
    (see correspondence) would make from them; every BatchNorm the identity plus its folded bias.
    SixdError when a graph has another layout or a network tensor has no counterpart."""
    shapes = {f"{pre}.{k}": tuple(v.shape) for pre, mod in modules.items() for k, v in mod.state_dict().items()}
    corr = correspondence(modules, write)
    found: dict[str, np.ndarray] = {}
    for g, path in graphs.items():
        arrays = _graph_arrays(path)
        for pos, (gshape, key, form) in corr[g].items():
            if pos >= len(arrays) or arrays[pos][1].shape != gshape:
                raise SixdError(f"bundle {where}: {path.name} does not have the layout this version of sixd exports "
                                f"for its model_config (tensor {pos}); it cannot be mapped back to torch")
            found[key] = _invert(form, arrays[pos][1], shapes[key]).astype(np.float32)
    for pre, mod in modules.items():
        state = mod.state_dict()
        bn = {n: m for n, m in mod.named_modules() if _is_bn(m)}
        fb = {k[len(pre) + 1:]: v for k, v in found.items() if k.startswith(pre + ".")}
        params = dict(mod.named_parameters())
        missing = [k for k in params if params[k].numel() > 1 and k not in fb and k.rsplit(".", 1)[0] not in bn]
        if missing:
            raise SixdError(f"bundle {where}: no graph tensor for {len(missing)} torch tensor(s) "
                            f"({', '.join(missing[:3])}…); it cannot be imported")
        for k, v in fb.items():
            if k.rsplit(".", 1)[0] not in bn:
                state[k] = torch.from_numpy(v)
        for n, m in bn.items():
            state[f"{n}.weight"] = torch.ones_like(m.weight)
            state[f"{n}.running_mean"] = torch.zeros_like(m.running_mean)
            state[f"{n}.running_var"] = torch.full_like(m.running_var, 1.0 - m.eps)
            state[f"{n}.bias"] = torch.from_numpy(fb.get(f"{n}.bias", np.zeros(m.bias.shape, np.float32)))
        mod.load_state_dict(state)
        mod.eval()


def import_bundle(bundle_dir: Path | str):
    """(cfg, initializer, denoiser, manifest) in eval mode, carrying a pose bundle's weights;
    SixdError when the graphs cannot be mapped back or the modules differ from them (parity)."""
    bundle_dir = Path(bundle_dir)
    manifest = read_manifest(bundle_dir)
    if not manifest.model_config:
        raise SixdError(f"bundle {bundle_dir} records no model_config; it cannot be imported for training")
    cfg = config_from_dict(dict(manifest.model_config))
    init, den = build(cfg)
    init.eval(), den.eval()

    def write(folder: Path) -> dict[str, Path]:
        write_graphs(init, den, cfg, folder)
        return {g: folder / f"{g}.onnx" for g in GRAPHS}

    import_weights(bundle_dir, {"init": init, "den": den}, write,
                   {g: bundle_dir / manifest.graphs[g]["file"] for g in GRAPHS})
    worst = max(v for r in parity(init, den, bundle_dir, cfg).values() for v in r.values())
    if not worst <= PARITY_TOL * 10:
        raise SixdError(f"bundle {bundle_dir}: the imported torch modules differ from its graphs by {worst:.2e}")
    return cfg, init, den, manifest


def import_detector_bundle(bundle_dir: Path | str):
    """(cfg, detector network in eval mode, manifest) carrying a detector bundle's weights."""
    from sixd_models.detector import CenterNet, detector_config_from_dict

    from .detector_export import parity as detector_parity
    from .detector_export import write_graph
    bundle_dir = Path(bundle_dir)
    manifest = read_detector_manifest(bundle_dir)
    cfg = detector_config_from_dict(dict(manifest.model_config))
    net = CenterNet(cfg).eval()

    def write(folder: Path) -> dict[str, Path]:
        write_graph(net, cfg, folder / "detector.onnx")
        return {"detector": folder / "detector.onnx"}

    path = bundle_dir / manifest.graph["file"]
    import_weights(bundle_dir, {"net": net}, write, {"detector": path})
    rep = detector_parity(net, path, cfg)
    worst = max(v for r in rep.values() for k, v in r.items() if k != "peak_mismatch")
    if not worst <= PARITY_TOL * 10:
        raise SixdError(f"bundle {bundle_dir}: the imported detector differs from its graph by {worst:.2e}")
    return cfg, net, manifest
