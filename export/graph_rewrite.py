"""ONNX graph rewrites that make exported graphs run faster in onnxruntime, same function.

phase_deconv: ConvTranspose2d(k=4, stride 2, pad 1) [+ BatchNormalization] [+ Relu] becomes
sub-pixel convolution (Shi et al., CVPR 2016): one 2x2 Conv with 4*O output channels (BN folded
into its weights and bias, Relu fused) over the input padded by 1, whose four channel blocks,
shifted by the output phase (a, b) in {0,1}^2, interleave by DepthToSpace (DCR) into the 2x
upsampled output. onnxruntime runs Conv much better than ConvTranspose, and its static int8
quantizer turns Conv into QLinearConv while ConvTranspose stays fp32.

Output row 2i+a of the transposed conv draws on input rows (i-1, i) with kernel rows (3, 1) for
a = 0 and on rows (i, i+1) with kernel rows (2, 0) for a = 1 (columns likewise); on the padded
input those are rows (i+a, i+a+1), the 2x2 window of Conv output row i+a.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

TAPS = {0: [3, 1], 1: [2, 0]}
PHASES = ((0, 0), (0, 1), (1, 0), (1, 1))
_END = 2 ** 62                                   # "to the end" for Slice


def _attrs(node) -> dict:
    from onnx import helper
    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def _rewritable(node, inits: dict) -> bool:
    a = _attrs(node)
    return (node.op_type == "ConvTranspose" and len(node.input) == 2 and node.input[1] in inits
            and list(a.get("kernel_shape", [])) == [4, 4] and list(a.get("strides", [])) == [2, 2]
            and list(a.get("pads", [])) == [1, 1, 1, 1] and a.get("group", 1) == 1
            and list(a.get("dilations", [1, 1])) == [1, 1] and not any(a.get("output_padding", []))
            and not a.get("output_shape") and a.get("auto_pad", b"NOTSET") in (b"NOTSET", "NOTSET"))


def phase_weights(w: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """ConvTranspose weight (C,O,4,4) and per-channel scale (O,) -> Conv weight (4O,C,2,2), phase-major."""
    return np.concatenate([w[:, :, TAPS[a]][:, :, :, TAPS[b]].transpose(1, 0, 2, 3) * scale[:, None, None, None]
                           for a, b in PHASES])


def phase_deconv(model) -> int:
    """Rewrite every eligible ConvTranspose [+ BN] [+ Relu] of an onnx.ModelProto in place; -> how many."""
    from onnx import helper, numpy_helper
    g = model.graph
    inits = {i.name: i for i in g.initializer}
    for n in g.node:                   # the torch exporter shares equal constants through Identity nodes
        if n.op_type == "Identity" and n.input[0] in inits:
            inits[n.output[0]] = inits[n.input[0]]
    consumers: dict[str, list] = {}
    for n in g.node:
        for x in n.input:
            consumers.setdefault(x, []).append(n)
    outputs = {o.name for o in g.output}
    nodes, dropped, new_inits, count = [], set(), [], 0

    def only_consumer(name: str, op: str):
        c = consumers.get(name, [])
        return c[0] if len(c) == 1 and c[0].op_type == op and name not in outputs else None

    for n in g.node:
        if id(n) in dropped:
            continue
        if not _rewritable(n, inits):
            nodes.append(n)
            continue
        w = numpy_helper.to_array(inits[n.input[1]]).astype(np.float64)          # (C, O, 4, 4)
        o = w.shape[1]
        scale, shift, out = np.ones(o), np.zeros(o), n.output[0]
        bn = only_consumer(out, "BatchNormalization")
        if bn is not None and len(bn.output) == 1 and all(x in inits for x in bn.input[1:5]):
            gamma, beta, mean, var = (numpy_helper.to_array(inits[x]).astype(np.float64) for x in bn.input[1:5])
            scale = gamma / np.sqrt(var + _attrs(bn).get("epsilon", 1e-5))
            shift = beta - mean * scale
            dropped.add(id(bn))
            out = bn.output[0]
        relu = only_consumer(out, "Relu")
        if relu is not None:
            dropped.add(id(relu))
            out = relu.output[0]
        p = f"phase_deconv{count}"
        count += 1
        new_inits += [numpy_helper.from_array(np.array([0, 0, 1, 1, 0, 0, 1, 1], np.int64), p + "_pads"),
                      numpy_helper.from_array(phase_weights(w, scale).astype(np.float32), p + "_w"),
                      numpy_helper.from_array(np.tile(shift, 4).astype(np.float32), p + "_b"),
                      numpy_helper.from_array(np.array([1, 2, 3], np.int64), p + "_axes")]
        nodes += [helper.make_node("Pad", [n.input[0], p + "_pads"], [p + "_xp"]),
                  helper.make_node("Conv", [p + "_xp", p + "_w", p + "_b"], [p + "_y"], kernel_shape=[2, 2])]
        y = p + "_y"
        if relu is not None:
            nodes.append(helper.make_node("Relu", [y], [p + "_yr"]))
            y = p + "_yr"
        blocks = []
        for i, (a, b) in enumerate(PHASES):          # block i, rows a.., cols b.. of the (H+1, W+1) output
            new_inits += [numpy_helper.from_array(np.array([i * o, a, b], np.int64), f"{p}_start{i}"),
                          numpy_helper.from_array(np.array([(i + 1) * o, -1 if a == 0 else _END,
                                                            -1 if b == 0 else _END], np.int64), f"{p}_end{i}")]
            nodes.append(helper.make_node("Slice", [y, f"{p}_start{i}", f"{p}_end{i}", p + "_axes"], [f"{p}_ph{i}"]))
            blocks.append(f"{p}_ph{i}")
        nodes += [helper.make_node("Concat", blocks, [p + "_cat"], axis=1),
                  helper.make_node("DepthToSpace", [p + "_cat"], [out], blocksize=2, mode="DCR")]
    if count:
        while True:                    # drop Identity nodes left without a consumer (the folded BNs' inputs)
            needed = {x for nd in nodes for x in nd.input} | outputs
            kept = [nd for nd in nodes if nd.op_type != "Identity" or nd.output[0] in needed]
            if len(kept) == len(nodes):
                break
            nodes = kept
        produced = {x for nd in nodes for x in nd.output}
        vi = [v for v in g.value_info if v.name in produced]
        del g.value_info[:]
        g.value_info.extend(vi)
        used = {x for nd in nodes for x in nd.input}
        keep = [i for i in g.initializer if i.name in used]
        del g.initializer[:]
        g.initializer.extend(keep + new_inits)
        del g.node[:]
        g.node.extend(nodes)
    return count


def rewrite_initializer(path: Path | str) -> int:
    """phase_deconv on an ONNX file, in place (written only when something changed); -> how many."""
    import onnx
    m = onnx.load(str(path))
    n = phase_deconv(m)
    if n:
        onnx.save(m, str(path))
    return n
