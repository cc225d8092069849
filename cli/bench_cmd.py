"""`sixd bench`: per-stage timings, graph GFLOP/s vs a matmul peak, torch baseline, memory."""
from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from sixd_infer.errors import SixdError

from .main import app, console, run_guarded

STAGE_LABELS = {"roi": "ROI preparation", "initializer": "initializer", "keypoints": "heatmap argmax",
                "moc": "MoC fit + sampling",
                "encoder": "encoder", "ddim": "DDIM loop", "pnp": "PnP", "refine": "edge refinement",
                "total": "total"}


def _ms(s: dict | None) -> str:
    return "-" if not s or s.get("n", 1) == 0 else f"{s['median']:.1f} / {s['p90']:.1f}"


def _x(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}x"


def _paths(p: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(p.items()))


def render(res: dict, command: str | None = None, out=None) -> None:
    """Print a run_benchmark result as rich tables."""
    c = out or (console if console.is_terminal else Console(width=max(console.width, 120)))
    m, b = res["machine"], res["bundle"]
    if command:
        c.print(f"[bold]$ {command}[/]", highlight=False, soft_wrap=True)
    v = m["versions"]
    c.print(f"machine: {m['cpu']}, {m['cores']} cores ({m['cores_usable']} usable), SIMD {' '.join(m['simd']) or '-'}; "
            f"load avg {m['loadavg_1m']} -> {m.get('loadavg_1m_end', '?')}", highlight=False, soft_wrap=True)
    c.print("versions: " + ", ".join(f"{k} {v[k]}" for k in ("numpy", "onnxruntime", "opencv", "torch", "onnx")
                                     if v.get(k)), highlight=False, soft_wrap=True)
    c.print(f"bundle: {b['obj_name']} ({b['obj_id']}) {b['path']} - config {b['model_config']}, "
            f"{'trained' if b['trained'] else 'UNTRAINED (random weights)'}, R={b['roi_size']}, N={b['n_keypoints']}, "
            f"M={b['samples']}, {b['steps']} DDIM steps, {res['options']['threads']} threads", highlight=False,
            soft_wrap=True)
    if "int8" in b:
        c.print("int8 bundle: " + b["int8"]["path"] + " - " + "; ".join(f"{g} {p}" for g, p in
                                                                       b["int8"]["precision"].items()),
                highlight=False, soft_wrap=True)

    s_ort, s_t, s_8 = res["single"]["ort"], res["single"].get("torch"), res["single"].get("int8")
    b_ort, b_t, b_8 = res["batched"]["ort"], res["batched"].get("torch"), res["batched"].get("int8")
    n = res["options"]["repeats"]
    dv = res["bundle"].get("diffusion_views", 1)
    t = Table(title=f"one object per call (PoseEstimator.predict, diffusion path"
                    f"{f', {dv} views' if dv > 1 else ''}), ms over {n} runs after a warm-up")
    for col in (("stage", "ort\nmedian", "ort\np90") + (("torch\nmedian", "torch\np90", "torch /\nort") if s_t else ())
                + (("int8\nmedian", "int8\np90", "ort /\nint8") if s_8 else ())):
        t.add_column(col, justify="left" if col == "stage" else "right")
    for st, label in STAGE_LABELS.items():
        o = s_ort["stages"].get(st)
        if o is None:
            continue
        row = [label, f"{o['median']:.1f}", f"{o['p90']:.1f}"]
        for other, ratio in ((s_t, "torch_over_ort"), (s_8, "ort_over_int8")):
            if other:
                tt = other["stages"].get(st)
                row += ["-", "-", "-"] if tt is None else [f"{tt['median']:.1f}", f"{tt['p90']:.1f}",
                                                         _x(res["single"][ratio].get(st))]
        t.add_row(*row, style="bold" if st == "total" else None)
    c.print(t)
    if "torch_over_int8_total" in res["single"]:
        c.print(f"torch eager (fp32) / onnxruntime int8, total per object: {_x(res['single']['torch_over_int8_total'])}",
                highlight=False)
    if "heatmap" in res:
        h = res["heatmap"]
        t = Table(title=f"heatmap path (argmax, PnP), one object per call, ms over {n} runs; the bundle's "
                        f"views: {h['bundle_views']}")
        cols = [k for k in h if k.startswith("views_")]
        for col in ["stage"] + [f"{k.replace('_', ' ')}\nmedian / p90" for k in cols]:
            t.add_column(col, justify="left" if col == "stage" else "right")
        for st, label in STAGE_LABELS.items():
            if st in h[cols[0]]:
                t.add_row(label, *[f"{h[k][st]['median']:.1f} / {h[k][st]['p90']:.1f}" if st in h[k] else "-"
                                   for k in cols], style="bold" if st == "total" else None)
        c.print(t)
    bs = b_ort["batch_sizes"]
    t = Table(title=f"one image's detections as one batch (B = {bs['min']:.0f}..{bs['median']:.0f} median), "
                    f"ms over {n} images")
    for col in (("stage", "ort batch\nmed / p90", "ort per\nobject")
                + (("torch batch\nmed / p90", "torch per\nobject", "torch /\nort") if b_t else ())
                + (("int8 batch\nmed / p90", "int8 per\nobject", "ort /\nint8") if b_8 else ())):
        t.add_column(col, justify="left" if col == "stage" else "right")
    for st, label in STAGE_LABELS.items():
        o = b_ort["stages"].get(st)
        if o is None:
            continue
        row = [label, _ms(o), f"{b_ort['per_object'][st]['median']:.1f}"]
        for other, ratio in ((b_t, "torch_over_ort"), (b_8, "ort_over_int8")):
            if other:
                tt = other["stages"].get(st)
                row += ["-", "-", "-"] if tt is None else [_ms(tt), f"{other['per_object'][st]['median']:.1f}",
                                                         _x(res["batched"][ratio].get(st))]
        t.add_row(*row, style="bold" if st == "total" else None)
    c.print(t)
    c.print(f"PnP paths - one object: {_paths(s_ort['pnp_paths'])}; batched: {_paths(b_ort['pnp_paths'])}",
            highlight=False)

    if "detector" in res:
        d = res["detector"]
        t = Table(title=f"detector {d['path']}: ms per {d['image'][0]}x{d['image'][1]} photograph (input "
                        f"{d['input'][0]}x{d['input'][1]}, {d['boxes_per_image']:.0f} boxes median), over {n} runs")
        for col in ("stage", "median", "p90"):
            t.add_column(col, justify="left" if col == "stage" else "right")
        rows = [("prep", "letterbox"), ("graph", "graph"), ("post", "decode + NMS"), ("total", "total")]
        if "verify" in d["stages"]:
            from sixd_infer.verify import TOP_K
            rows += [("verify", f"verify ({d['verified_boxes_per_image']:.0f} boxes median: the best {TOP_K} of each of "
                                f"{len(d['verified_objects'])} objects)"),
                     ("verified_total", "total, verified")]
        for st, label in rows:
            o = d["stages"][st]
            t.add_row(label, f"{o['median']:.1f}", f"{o['p90']:.1f}",
                      style="bold" if st in ("total", "verified_total") else None)
        c.print(t)
    pk = res["matmul"]
    g = Table(title=f"ONNX graphs alone, between samples of a numpy float32 {pk['n']}^2 matmul "
                    f"(peak {pk['gflops']:.0f} GFLOP/s median, {pk['gflops_best']:.0f} best)")
    i8 = any("int8_ms" in r for r in res["graphs"])
    for col in (("graph", "B", "M", "threads", "GFLOP", "ort ms\nmed / p90", "GFLOP/s", "matmul\nGFLOP/s", "% of\npeak",
                 "torch ms\nmedian", "torch /\nort") + (("int8 ms\nmedian", "ort /\nint8", "int8 % of\nfp32 peak")
                                                         if i8 else ())):
        g.add_column(col, justify="left" if col == "graph" else "right")
    for r in res["graphs"]:
        row = [r["graph"], str(r["B"]), "-" if r["M"] is None else str(r["M"]),
               "/".join(str(v) for v in r.get("threads", {}).values()) or "-",
               f"{r['flops'] / 1e9:.3f}" if "flops" in r else "-", _ms(r["ort_ms"]),
               f"{r['gflops_per_s']:.1f}" if "gflops_per_s" in r else "-", f"{r['peak_gflops']:.0f}",
               f"{100 * r['efficiency']:.0f}%" if "efficiency" in r else "-",
               f"{r['torch_ms']['median']:.1f}" if "torch_ms" in r else "-", _x(r.get("torch_over_ort"))]
        if i8:
            row += [f"{r['int8_ms']['median']:.1f}", _x(r.get("ort_over_int8")),
                    f"{100 * r['int8_efficiency']:.0f}%" if "int8_efficiency" in r else "-"]
        g.add_row(*row)
    c.print(g)

    sw = Table(title="batch size sweep: keypoints (initializer + MoC + encoder + DDIM), onnxruntime")
    s8 = res.get("sweep_int8")
    for col in ("B", "ms per batch\nmed / p90", "ms per object", "objects/s") + (
            ("int8 ms per\nobject", "int8\nobjects/s") if s8 else ()):
        sw.add_column(col, justify="right")
    for i, r in enumerate(res["sweep"]):
        row = [str(r["B"]), _ms(r["batch_ms"]), f"{r['ms_per_object']:.1f}", f"{r['objects_per_s']:.2f}"]
        if s8:
            row += [f"{s8[i]['ms_per_object']:.1f}", f"{s8[i]['objects_per_s']:.2f}"]
        sw.add_row(*row)
    c.print(sw)

    th = Table(title="throughput and memory")
    th.add_column("measure")
    th.add_column("value", justify="right")
    th.add_row("1 object per call (1000 / median total)", f"{s_ort['objects_per_s']:.2f} objects/s")
    th.add_row("one image per batch", f"{b_ort['objects_per_s']:.2f} objects/s")
    if s_8:
        th.add_row("int8: 1 object per call / one image per batch",
                   f"{s_8['objects_per_s']:.2f} / {b_8['objects_per_s']:.2f} objects/s")
    for key, tag in (("split", ""), ("split_int8", "int8: ")):
        if key in res:
            sp = res[key]
            th.add_row(f"{tag}whole split ({sp['images']} images, {sp['objects']} objects, image read included)",
                       f"{sp['objects_per_s']:.2f} objects/s ({sp['wall_s']:.1f} s)")
    mem = res["memory"]
    th.add_row("peak RSS of this process, onnxruntime only", f"{mem['bench_ort_peak_rss_mb']:.0f} MB")
    if "bench_with_torch_peak_rss_mb" in mem:
        th.add_row("peak RSS of this process after the torch baseline", f"{mem['bench_with_torch_peak_rss_mb']:.0f} MB")
    for key, tag in (("sixd_predict", ""), ("sixd_predict_int8", ", int8 bundle")):
        if key in mem:
            p = mem[key]
            th.add_row(f"peak RSS of `sixd predict` (subprocess){tag}"
                       + ("" if p["ok"] else f" [red](exit {p['exit_code']})[/]"),
                       f"{p['peak_rss_mb']:.0f} MB ({p['wall_s']:.1f} s)")
    if "keypoints_max_diff_px" in res["single"]:
        th.add_row("torch vs ort keypoints, max abs diff", f"{res['single']['keypoints_max_diff_px']:.2e} px")
    if "int8_keypoints_max_diff_px" in res["single"]:
        th.add_row("int8 vs fp32 keypoints, max abs diff", f"{res['single']['int8_keypoints_max_diff_px']:.2f} px")
    c.print(th)
    for n in res.get("notes", []):
        c.print(f"[yellow]note:[/] {n}", highlight=False, soft_wrap=True)


def parse_batch_sizes(text: str) -> tuple[int, ...]:
    try:
        vals = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise SixdError(f"--batch-sizes must be comma-separated integers, got {text!r}") from None
    if not vals or min(vals) < 1:
        raise SixdError(f"--batch-sizes must be positive integers, got {text!r}")
    return vals


def torch_side():
    """sixd_export.torch_baseline where torch is installed (it imports torch only when used), else None."""
    import importlib.util
    if importlib.util.find_spec("torch") is None:
        return None
    from sixd_export import torch_baseline
    return torch_baseline


@app.command()
def bench(
    bundle: str = typer.Option("duck", "--bundle", help="Bundle: object name (duck) or folder."),
    config: Optional[str] = typer.Option(None, "--config", help="Benchmark an untrained random-weight bundle of "
                                         "this preset instead (lite, lite2, small, paper, tiny); needs torch."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="stage2.pt of --bundle, for the torch baseline."),
    model_dir: Optional[Path] = typer.Option(None, "--model-dir", help="Extra folder of bundles."),
    dataset: Optional[Path] = typer.Option(None, "--dataset", help="BOP root with real photographs "
                                           "(default ../shared/data/lmo)."),
    detections: Optional[Path] = typer.Option(None, "--detections", help="Detections (default: the dataset's detections/*.json)."),
    cache: Optional[Path] = typer.Option(None, "--cache", help="Where random bundles are built (default ~/.cache/sixd/bench)."),
    repeats: int = typer.Option(10, "--repeats", help="Timed runs per measurement (after one warm-up)."),
    threads: int = typer.Option(2, "--threads", help="onnxruntime and torch intra-op threads."),
    samples: Optional[int] = typer.Option(None, "--samples", help="Sample sets M (default: bundle's)."),
    steps: Optional[int] = typer.Option(None, "--steps", help="DDIM steps (default: bundle's)."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    split_images: Optional[int] = typer.Option(None, "--split-images", help="Throughput over the first N images "
                                               "only (default: the whole split)."),
    batch_sizes: str = typer.Option("1,2,4,8", "--batch-sizes", help="Batch sizes of the sweep."),
    no_torch: bool = typer.Option(False, "--no-torch", help="Skip the torch eager baseline."),
    no_predict_rss: bool = typer.Option(False, "--no-predict-rss", help="Skip the `sixd predict` memory run."),
    no_split: bool = typer.Option(False, "--no-split", help="Skip the whole-split throughput."),
    int8: Optional[str] = typer.Option(None, "--int8", help="An int8 bundle of the same network (folder, or object "
                                       "name for a shipped/--model-dir one), run beside the fp32 one."),
    int8_calib: Optional[Path] = typer.Option(None, "--int8-calib", help="Synthetic BOP data (sixd synth): build "
                                              "the int8 bundle from --bundle/--config with it (needs torch)."),
    n_calib: int = typer.Option(32, "--n-calib", help="Calibration ROIs for --int8-calib."),
    detector: Optional[str] = typer.Option("auto", "--detector", help="Detector bundle folder to time on the "
                                           "photographs; auto: the installed one, if any; none: skip."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write all figures as JSON."),
):
    """Where each millisecond goes: per-stage median/p90, graph GFLOP/s vs matmul peak, torch baseline, memory."""
    from sixd_export.bench import DEFAULT_CACHE, DEFAULT_DATASET, BenchOptions, run_benchmark, write_json

    def go():
        opt = BenchOptions(bundle=bundle, config=config, checkpoint=str(checkpoint) if checkpoint else None,
                           model_dir=str(model_dir) if model_dir else None,
                           dataset=str(dataset or DEFAULT_DATASET), detections=str(detections) if detections else None,
                           cache=str(cache or DEFAULT_CACHE), repeats=repeats, threads=threads, samples=samples,
                           steps=steps, device=device, split_images=split_images,
                           batch_sizes=parse_batch_sizes(batch_sizes), torch=not no_torch,
                           predict_rss=not no_predict_rss, split=not no_split,
                           int8=str(int8) if int8 else None, int8_calib=str(int8_calib) if int8_calib else None,
                           n_calib=n_calib, detector=None if detector == "none" else detector)
        argv0 = sys.argv[0]
        head = ["python", argv0] if argv0.endswith(".py") else ["sixd"]
        command = shlex.join(head + sys.argv[1:])
        with console.status("benchmarking") as status:
            res = run_benchmark(opt, progress=lambda s: status.update(f"benchmarking: {s}"), torch_side=torch_side())
        res["command"] = command
        render(res, command)
        if json_out:
            write_json(res, json_out)
            console.print(f"figures written to {json_out}")
    run_guarded(go)
