"""onnxruntime sessions with the options that pay on a small CPU."""
from __future__ import annotations

import sys
from pathlib import Path

import onnxruntime as ort

from .errors import SixdError


def make_session(path: Path, threads: int = 2, device: str = "cpu") -> ort.InferenceSession:
    """An InferenceSession; thread spinning off (several sessions share one process).

    device "cuda" uses the CUDA execution provider when onnxruntime has it, else falls back to
    the CPU with a one-line message on stderr.
    """
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    providers = ["CPUExecutionProvider"]
    if device == "cuda":
        if "CUDAExecutionProvider" in ort.get_available_providers():
            providers = ["CUDAExecutionProvider", "CPUExecutionProvider"]
        else:
            print("sixd: CUDA execution provider not available in this onnxruntime; running on the CPU",
                  file=sys.stderr)
    elif device != "cpu":
        raise SixdError(f"unknown device {device!r}: use cpu or cuda")
    try:
        return ort.InferenceSession(str(path), so, providers=providers)
    except Exception as e:  # onnxruntime raises its own exception types for corrupt files
        raise SixdError(f"cannot load {path}: {str(e).splitlines()[0][:200]}; re-export the bundle") from None
