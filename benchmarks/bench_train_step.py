"""Training throughput on this CPU, fp32 against bf16 autocast, one process: the pose network's
initializer (stage 1) or the detector.

One step is what `sixd train` / `sixd train-detector` runs: channels-last input, the heatmap + size
loss of `stage1_loss` (the detector: CenterNet's `detector_loss` on 6 boxes an image), AdamW over the
trainable parameters (the pretrained backbone's stem and first blocks frozen, as `prepare_training`
does). Random batches: the data pipeline runs in its own thread or processes in training, so it is
left out. Prints a table of the median s per step, ROIs (images) per s, and the ratio to fp32; the
two precisions alternate in rounds, so that a shared machine's load falls on both.

    python benchmarks/bench_train_step.py --config lite --batch 32 --steps 5 --rounds 4
    python benchmarks/bench_train_step.py --config small --batch 32 --threads 2
    python benchmarks/bench_train_step.py --net detector --input 448x336 --batch 16 --steps 2

`sixd train` and `sixd train-detector` autocast to bf16 by default only where the CPU has AMX
(`models.config.native_bf16`); `--bf16/--no-bf16` override it. This script measures whether that
default is right on a machine. On a 2-core AMD EPYC with AVX512-BF16 and no AMX: the pose network
(`lite`, batch 32) 0.72-0.86x fp32 in bf16, the detector (448x336, batch 16) 1.03-1.19x.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
import torch

from sixd_models.config import TrainConfig, get_config, native_bf16
from sixd_models.networks import build
from sixd_models.train import _autocast, _optimise, _train_mode, prepare_training, stage1_loss


def trainer(cfg, tcfg: TrainConfig, batch: int):
    """(the network, a function that runs n training steps and returns their seconds each)."""
    torch.manual_seed(0)
    init, _ = build(cfg)
    init, frozen, opt = prepare_training(init, tcfg, {})
    _train_mode(init, frozen)
    rng = np.random.default_rng(0)
    h = cfg.heatmap_size
    b = {"roi": torch.from_numpy(rng.random((batch, 3, cfg.roi_size, cfg.roi_size), np.float32)),
         "obj": torch.from_numpy(rng.integers(0, cfg.n_objects, batch)),
         "heatmaps": torch.from_numpy(rng.random((batch, cfg.n_keypoints, h, h), np.float32)),
         "log_size": torch.from_numpy(rng.normal(0, 0.1, batch).astype(np.float32)),
         "mask": torch.from_numpy(rng.random((batch, h, h), np.float32))}
    x = b["roi"].contiguous(memory_format=torch.channels_last)

    def run(n: int) -> list[float]:
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            with _autocast(tcfg):
                loss = stage1_loss(init, x, b["obj"], b, tcfg)
            _optimise(opt, loss)
            times.append(time.perf_counter() - t0)
        return times
    return init, run


def detector_trainer(size: str, tcfg: TrainConfig, batch: int, n_objects: int):
    """The same for the detector at input WxH px (random images, 6 random boxes an image), with the
    detector's own training settings (DetectorTrainConfig) but tcfg's precision, threads and frozen blocks."""
    from sixd_models.detector import CenterNet, DetectorConfig, centernet_targets, detector_loss
    from sixd_models.detector_train import DetectorTrainConfig
    w, h = (int(v) for v in size.lower().split("x"))
    cfg = DetectorConfig(input_width=w, input_height=h, n_objects=n_objects)
    dtc = DetectorTrainConfig(bf16=tcfg.bf16, threads=tcfg.threads, freeze_blocks=tcfg.freeze_blocks)
    torch.manual_seed(0)
    net, frozen, opt = prepare_training(CenterNet(cfg), dtc, {})
    _train_mode(net, frozen)
    rng = np.random.default_rng(0)
    tg = [centernet_targets(np.c_[rng.uniform(0, w * 0.7, (6, 1)), rng.uniform(0, h * 0.7, (6, 1)),
                                  rng.uniform(0.1 * w, 0.3 * w, (6, 2))], rng.integers(0, n_objects, 6), cfg)
          for _ in range(batch)]
    b = {k: torch.from_numpy(np.stack([t[k] for t in tg])) for k in tg[0]}
    x = torch.from_numpy(rng.random((batch, 3, h, w), np.float32)).contiguous(memory_format=torch.channels_last)

    def run(n: int) -> list[float]:
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            with _autocast(dtc):
                out = net(x)
            _optimise(opt, detector_loss(out, b, dtc.size_weight, dtc.offset_weight)[0])
            times.append(time.perf_counter() - t0)
        return times
    return net, run


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--net", choices=("pose", "detector"), default="pose")
    ap.add_argument("--config", default="lite", help="Pose model preset or JSON file (default lite).")
    ap.add_argument("--input", default="448x336", help="The detector's input WxH px (default 448x336, as shipped).")
    ap.add_argument("--objects", type=int, default=8, help="Objects of the network (default 8, as lmo8).")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=5, help="Timed steps per precision and round.")
    ap.add_argument("--rounds", type=int, default=4,
                    help="Rounds, the precisions alternating in each (a shared machine's load hits both alike).")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--freeze-blocks", type=int, default=3)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    cfg = replace(get_config(a.config), n_objects=a.objects)
    tcfgs = {bf16: replace(TrainConfig(), bf16=bf16, threads=a.threads, freeze_blocks=a.freeze_blocks)
             for bf16 in (False, True)}
    runs = {bf16: (trainer(cfg, tc, a.batch) if a.net == "pose" else detector_trainer(a.input, tc, a.batch, a.objects))
            for bf16, tc in tcfgs.items()}
    times = {bf16: [] for bf16 in runs}
    for bf16, (_, run) in runs.items():
        run(a.warmup)
    for _ in range(a.rounds):
        for bf16, (_, run) in runs.items():
            times[bf16] += run(a.steps)
    rows = []
    for bf16, ts in times.items():
        s = float(np.median(ts))
        rows.append({"precision": "bf16 autocast" if bf16 else "fp32", "s_per_step": s, "rois_per_s": a.batch / s})
    base = rows[0]["s_per_step"]
    what = f"pose config {cfg.name}" if a.net == "pose" else f"detector at {a.input}"
    print(f"{what}, {a.objects} objects, batch {a.batch}, {a.threads} threads, torch {torch.__version__}; "
          f"CPU bf16 default (AMX): {native_bf16()}")
    print(f"| precision | s per step | {'ROIs' if a.net == 'pose' else 'images'}/s | speed vs fp32 |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['precision']} | {r['s_per_step']:.3f} | {r['rois_per_s']:.1f} | {base / r['s_per_step']:.2f}x |")
    return rows


if __name__ == "__main__":
    main()
