"""onnxruntime sessions with the options that pay on a small CPU."""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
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


class AdaptiveSession:
    """One graph as two CPU sessions, 1 and `threads` intra-op threads, run on whichever is faster
    for each input shape: the first `trials` calls per session of a new shape take turns (the first
    call of each, a warm-up, is not counted), the rest go to the single thread only when its median
    time was at least `margin` lower (a wrong pick of the single thread costs far more than the
    other way round).

    Small graphs at batch 1 lose more to handing work between threads than a second core gives
    (the shipped step: 1.6 ms on 1 thread, 1.9 ms on 2), larger batches gain. Both sessions give
    bit-identical outputs (onnxruntime splits the work across threads, not the sums), so the
    choice never changes a result. Same run / get_inputs / get_outputs / get_providers as a session.
    """

    def __init__(self, path: Path, threads: int = 2, trials: int = 3, margin: float = 0.05):
        self.sessions = (make_session(path, threads=1), make_session(path, threads=threads))
        self.n_threads = (1, threads)
        self.trials, self.margin = trials, margin
        self.times: dict[tuple, tuple[list, list]] = {}
        self.choice: dict[tuple, int] = {}

    @staticmethod
    def _key(feeds: dict) -> tuple:
        return tuple((k, v.shape) for k, v in sorted(feeds.items()))

    def run(self, output_names, feeds: dict):
        key = self._key(feeds)
        if key in self.choice:
            return self.sessions[self.choice[key]].run(output_names, feeds)
        t = self.times.setdefault(key, ([], []))
        i = 0 if len(t[0]) <= len(t[1]) else 1
        t0 = time.perf_counter()
        out = self.sessions[i].run(output_names, feeds)
        t[i].append(time.perf_counter() - t0)
        if min(len(t[0]), len(t[1])) > self.trials:                          # warm-up call dropped
            one_wins = np.median(t[0][1:]) < (1.0 - self.margin) * np.median(t[1][1:])
            self.choice[key] = 0 if one_wins else 1
            del self.times[key]
        return out

    def settle(self, feeds: dict) -> int:
        """Run these feeds until their shape has its pick; -> the thread count picked."""
        while self._key(feeds) not in self.choice:
            self.run(None, feeds)
        return self.n_threads[self.choice[self._key(feeds)]]

    def get_inputs(self):
        return self.sessions[1].get_inputs()

    def get_outputs(self):
        return self.sessions[1].get_outputs()

    def get_providers(self):
        return self.sessions[1].get_providers()
