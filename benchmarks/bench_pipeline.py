"""Where each millisecond of a pose goes: the same measurement as `sixd bench`.

    python benchmarks/bench_pipeline.py --config paper --repeats 20 --json bench_paper.json
    python benchmarks/bench_pipeline.py --bundle duck --checkpoint ../runs/duck_small/stage2.pt
    python benchmarks/bench_pipeline.py --help

Real ROIs from the LM-O photographs in ../shared/data/lmo with their detections; per stage (ROI
preparation, initializer, MoC fit + sampling, encoder, DDIM loop, PnP) median and p90 for one
object and for one image's detections as a batch, a batch-size sweep, whole-split objects/s, each
ONNX graph's GFLOP/s beside a numpy matmul peak of the same run, the torch eager baseline on the
same checkpoint, and peak RSS (this process and a `sixd predict` subprocess). The library code is
sixd_export.bench; the options and tables are those of sixd_cli.bench_cmd.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install

import typer  # noqa: E402

from sixd_cli.bench_cmd import bench  # noqa: E402

if __name__ == "__main__":
    typer.run(bench)
