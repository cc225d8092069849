"""Torch-side commands: `sixd synth`, `sixd train`, `sixd export`, `sixd train-detector`,
`sixd export-detector` (need the [train] extra)."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import List, Optional

import numpy as np
import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from sixd_infer.errors import SixdError

from sixd_models.datasets import object_meta

from .main import app, console, run_guarded


def _need_train_extra():
    import importlib.util
    if importlib.util.find_spec("torch") is None:
        raise SixdError("this command needs the training extra: pip install 'sixd[train]'")


MACHINE_SETTINGS = ("threads", "device", "workers", "bf16")     # the invocation's, never restored on resume


def resumed_config(checkpoint: Path, tc):
    """tc with the training settings saved in checkpoint (its train_cfg), those of the machine
    excepted (threads, device, workers, bf16: the new invocation's, or the defaults where it runs): a
    resumed run goes on as it was trained (learning rate, augmentation, seed ...); the options given
    again are applied after this."""
    from dataclasses import fields
    from sixd_models.train import load_checkpoint
    saved = load_checkpoint(checkpoint).get("train_cfg", {})
    known = {f.name: f for f in fields(tc)}
    return replace(tc, **{k: tuple(v) if isinstance(getattr(tc, k), tuple) else v for k, v in saved.items()
                          if k in known and k not in MACHINE_SETTINGS})


def machine_options(device: str, workers: int, bf16: bool | None) -> dict:
    """The settings of the machine a run trains on (TrainConfig / DetectorTrainConfig fields):
    device checked, workers >= 1, bf16 autocast on by default on CUDA."""
    from sixd_models.train import train_device
    train_device(device)
    if workers < 1:
        raise SixdError(f"--workers {workers}: give 1 or more batch processes")
    if bf16 is None and device != "cpu":
        bf16 = True
    return {"device": device, "workers": workers, **({} if bf16 is None else {"bf16": bf16})}


DEVICE_HELP = "cpu, or cuda (a CUDA build of torch; bf16 autocast by default there)."
WORKERS_HELP = ("Processes that draw training batches (default 1: a background thread). Each keeps its own "
                "image cache, so memory grows with them; give a GPU as many as the CPU has cores.")


def _check_run_folder(out: Path, found: list[Path], names: list[str], resume: bool) -> None:
    """A run folder holding a checkpoint (found) is continued only with --resume; --resume needs one."""
    if found and not resume:
        raise SixdError(f"{out} already holds {found[0].name}: pass --resume to continue that run, "
                        "or choose another --out")
    if resume and not found:
        raise SixdError(f"--resume: {out} holds no {' or '.join(names)} to continue; drop --resume to start the run")


def _loss_callback(pg: Progress):
    """progress(stage, iteration, total, loss) for the training loops: one bar per stage."""
    tasks = {}

    def cb(st, i, total, loss):
        if st not in tasks:
            tasks[st] = pg.add_task(st, total=total, info="")
        pg.update(tasks[st], completed=i, info=f"loss {loss:.4f}")
    return cb


def _progress() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=console)


@app.command()
def synth(
    models_dir: Path = typer.Argument(..., help="BOP models folder (obj_XXXXXX.ply, mm)."),
    obj: List[str] = typer.Option(..., "--obj", help="Object(s) to render; repeat for several."),
    n: int = typer.Option(1000, "--n", help="Number of images."),
    out: Path = typer.Option(..., "--out", help="Output dataset root (BOP format)."),
    seed: int = typer.Option(0, "--seed"),
    scene_id: int = typer.Option(0, "--scene-id"),
    per_image: int = typer.Option(1, "--per-image", help="Objects per image (from --obj, with repeats)."),
    min_per_image: int = typer.Option(1, "--min-per-image", help="Fewest objects per image (the count is drawn "
                                      "uniformly from it to --per-image)."),
    distractors: int = typer.Option(3, "--distractors", help="Max distractor shapes per image."),
    backend: str = typer.Option("auto", "--backend", help="auto, gl (moderngl EGL) or numpy."),
    split: str = typer.Option("train", "--split", help="train, or test: also writes targets + GT-box detections."),
    backgrounds: Optional[Path] = typer.Option(None, "--backgrounds",
                                               help="Folder of photos/textures used for half the backgrounds."),
    poses: str = typer.Option("uniform", "--poses",
                              help="uniform (any rotation) or tabletop (resting on a table, camera above)."),
    cluster: float = typer.Option(0.0, "--cluster", help="Probability (0-1) that a target is placed overlapping "
                                  "another, in front or behind: occlusion between targets, as in LM-O."),
    clutter: int = typer.Option(0, "--clutter", help="Max photo-textured clutter shapes per image, placed beside "
                                "and behind the targets at their depth (needs --backgrounds for photo textures)."),
    photo_fraction: float = typer.Option(0.5, "--photo-fraction", help="Share (0-1) of the backgrounds that are "
                                         "photos from --backgrounds."),
    occluders: float = typer.Option(0.0, "--occluders", help="Probability (0-1) that a target gets a photo-textured "
                                    "shape in front of it that hides its lower part, as on a cluttered table."),
    distractor_meshes: Optional[Path] = typer.Option(None, "--distractor-meshes", help="Folder of mesh files "
                                                     "(.obj/.stl/.ply, any depth) whose shapes join the primitive "
                                                     "distractors and clutter (README: pybullet_data's meshes)."),
    table: float = typer.Option(0.0, "--table", help="Probability (0-1) that an image's targets rest on one table "
                                "plane drawn in perspective under them (photo, procedural or marker-board texture); "
                                "needs --poses tabletop."),
    confusers: float = typer.Option(0.0, "--confusers", help="Probability (0-1) that a distractor becomes a "
                                    "look-alike of one of the objects: its own shape in the object's colours."),
    harsh_light: float = typer.Option(0.0, "--harsh-light", help="Probability (0-1) that an image is lit by a hard "
                                      "light from any side (little ambient, up to grazing, saturating the lit side)."),
    detail: float = typer.Option(0.0, "--detail", help="Probability (0-1) that a target gets fine surface detail "
                                 "fixed to its surface (noise at 1.5-12 mm, finer in px the farther it is)."),
    shadows: float = typer.Option(0.0, "--shadows", help="Probability (0-1) that an image's shapes cast shadows "
                                  "from its light onto one another, themselves and the table (a shadow map)."),
    plain_clutter: float = typer.Option(0.0, "--plain-clutter", help="Probability (0-1) that a clutter shape or "
                                        "front occluder keeps a plain colour instead of a photo texture."),
):
    """Render synthetic training images in BOP format (rgb, depth, mask_visib, scene_gt*, camera)."""
    def go():
        _need_train_extra()
        from sixd_infer.objects import resolve_obj
        from sixd_models.synth import generate
        ids = [resolve_obj(o) for o in obj]
        if n < 1:
            raise SixdError("--n must be >= 1")
        if not 1 <= min_per_image <= per_image:
            raise SixdError(f"--min-per-image must be between 1 and --per-image ({per_image}), got {min_per_image}")
        with _progress() as pg:
            task = pg.add_task("synth", total=n, info="")
            generate(models_dir, ids, n, out, seed=seed, scene_id=scene_id, objects_per_image=(min_per_image, per_image),
                     n_distractors=(0, distractors), backend=backend, split=split, backgrounds_dir=backgrounds, poses=poses,
                     cluster=cluster, clutter=(0, clutter), photo_fraction=photo_fraction, occluders=occluders,
                     distractor_meshes=distractor_meshes, table=table, confusers=confusers, harsh_light=harsh_light,
                     detail=detail, shadows=shadows, plain_clutter=plain_clutter, progress=lambda i, tot: pg.update(task, completed=i))
        console.print(f"{n} images written under {out}")
        if split == "test":
            from sixd_models.synth import write_test_files
            c = write_test_files(out, models_dir)
            console.print(f"{c['n_targets']} targets in {out / 'test_targets_bop19.json'}, GT-box detections in "
                          f"{out / 'detections_gt.json'}")
    run_guarded(go)


@app.command()
def train(
    data: List[Path] = typer.Argument(..., help="Dataset roots with BOP scenes (from `sixd synth`)."),
    obj: List[str] = typer.Option(..., "--obj", help="Object(s); repeat to train one network for several."),
    models_dir: Path = typer.Option(..., "--models-dir", help="BOP models folder (PLY + models_info.json)."),
    out: Path = typer.Option(..., "--out", help="Run folder: checkpoints, keypoints, log.jsonl."),
    config: str = typer.Option("small", "--config", help="A preset (lite, lite2, lite-mask, small, paper, tiny) or a JSON file."),
    stage: str = typer.Option("all", "--stage", help="1, 2 or all."),
    stage1_iters: Optional[int] = typer.Option(None, "--stage1-iters"),
    stage2_iters: Optional[int] = typer.Option(None, "--stage2-iters"),
    batch: Optional[int] = typer.Option(None, "--batch"),
    lr: Optional[float] = typer.Option(None, "--lr"),
    threads: int = typer.Option(2, "--threads"),
    seed: Optional[int] = typer.Option(None, "--seed", help="Random seed (default 0; a resumed run keeps its own)."),
    init_from: Optional[Path] = typer.Option(None, "--init-from",
                                             help="Start stage 1 from the matching weights of another run's checkpoint, "
                                                  "or from a pose bundle folder (its ONNX graphs mapped back to torch; "
                                                  "then stage 2 starts from its denoiser too)."),
    resume: bool = typer.Option(False, "--resume",
                                help="Continue the run in --out from its last checkpoint (same objects and config)."),
    stage2_loss: Optional[str] = typer.Option(None, "--stage2-loss",
                                              help="Stage 2: the denoiser's loss on d0, mse or l1 (default: mse)."),
    bf16: Optional[bool] = typer.Option(None, "--bf16/--no-bf16",
                                        help="bfloat16 autocast (default: on where the CPU has AMX-BF16, off "
                                             "elsewhere: AVX512-BF16 alone measured slower than fp32)."),
    step_anchor: Optional[bool] = typer.Option(None, "--step-anchor/--no-step-anchor",
                                               help="Stage 2: the denoiser's d0 prediction starts from the heatmap "
                                                    "argmax (default: the stage-1 network's config)."),
    occlude: Optional[float] = typer.Option(None, "--occlude",
                                            help="Probability that a training ROI gets a pasted occluder over part of "
                                                 "its box and the box of the visible rest (default 0)."),
    surface: Optional[float] = typer.Option(None, "--surface",
                                            help="Probability that a training ROI's object gets a new surface (fine "
                                                 "noise, a smoothing or a sharpening inside its visible mask; default 0)."),
    min_visib: Optional[float] = typer.Option(None, "--min-visib",
                                              help="Train on instances at least this visible (default 0.3)."),
    stage2_last_fraction: Optional[float] = typer.Option(
        None, "--stage2-last-fraction",
        help="Stage 2: fraction of each batch at the last step k = K, the one step of a 1-step DDIM sampler "
             "(default 0: k uniform in 1..K)."),
    train_part: Optional[str] = typer.Option(
        None, "--train-part",
        help="Stage 1: all (default), size-head: train the depth head alone on the frozen network's "
             "features, so its heatmaps stay the start's (with --init-from), or mask-head: the visible-mask "
             "head alone (--config lite-mask)."),
    mask_weight: Optional[float] = typer.Option(None, "--mask-weight",
                                                help="Stage 1 with a mask head (--config lite-mask): weight of its "
                                                     "binary cross-entropy beside the heatmap loss (default 1)."),
    device: str = typer.Option("cpu", "--device", help=DEVICE_HELP),
    workers: int = typer.Option(1, "--workers", help=WORKERS_HELP),
    freeze_blocks: Optional[int] = typer.Option(
        None, "--freeze-blocks",
        help="Pretrained backbones: keep the stem and the first N MBConv blocks at their ImageNet weights "
             "(default: up to the end of the stride-4 stage, 3 for Lite0 as in lite, 4 for Lite2 as in lite2; "
             "0 freezes the stem alone)."),
):
    """Train the initializer (stage 1) and the denoiser (stage 2). A run folder that already holds a
    checkpoint of a stage to train is continued with --resume and refused without it."""
    def go():
        _need_train_extra()
        from sixd_infer.objects import resolve_obj
        from sixd_models import train as tr
        from sixd_models.config import TrainConfig, get_config
        from sixd_models.keypoints import surface_keypoints
        from sixd_models.render import load_mesh
        ids = list(dict.fromkeys(resolve_obj(o) for o in obj))
        cfg = get_config(config)
        if stage not in ("1", "2", "all"):
            raise SixdError(f"--stage {stage!r}: use 1, 2 or all")
        if init_from is not None and not (init_from.is_file() or (init_from / "manifest.json").is_file()):
            raise SixdError(f"--init-from {init_from} not found: give a stage1.pt, a stage2.pt or a pose bundle folder")
        stages = {"1": ["stage1"], "2": ["stage2"], "all": ["stage1", "stage2"]}[stage]
        found = [out / f"{s}.pt" for s in stages if (out / f"{s}.pt").exists()]
        _check_run_folder(out, found, [s + ".pt" for s in stages], resume)
        if resume and init_from is not None:
            raise SixdError("--resume continues a run from its own checkpoint; --init-from starts a new one: "
                            "give one of them")
        if resume and (out / "stage1.pt").exists():
            tr.check_resumable(tr.load_checkpoint(out / "stage1.pt"), ids, cfg, out / "stage1.pt")
        tc = TrainConfig(threads=threads)
        if stage2_loss not in (None, "mse", "l1"):
            raise SixdError(f"--stage2-loss {stage2_loss!r}: use mse or l1")
        if train_part not in (None, "all", "size-head", "mask-head"):
            raise SixdError(f"--train-part {train_part!r}: use all, size-head or mask-head")
        for flag, v in (("--occlude", occlude), ("--surface", surface), ("--min-visib", min_visib),
                        ("--stage2-last-fraction", stage2_last_fraction)):
            if v is not None and not 0.0 <= v <= 1.0:
                raise SixdError(f"{flag} {v}: give a fraction in [0, 1]")
        if freeze_blocks is not None and freeze_blocks < 0:
            raise SixdError(f"--freeze-blocks {freeze_blocks}: give a number of blocks >= 0")
        if mask_weight is not None and not (mask_weight >= 0 and get_config(config).mask_head):
            raise SixdError(f"--mask-weight {mask_weight}: give a weight >= 0, with a config that has a mask head "
                            "(--config lite-mask)")
        kw = {k: v for k, v in dict(stage1_iters=stage1_iters, stage2_iters=stage2_iters, batch_size=batch, lr=lr,
                                    stage2_loss=stage2_loss, occlude=occlude, surface=surface,
                                    min_visib_fract=min_visib, seed=seed,
                                    stage2_last_fraction=stage2_last_fraction,
                                    train_part=train_part, freeze_blocks=freeze_blocks,
                                    mask_weight=mask_weight).items() if v is not None}
        if freeze_blocks is None and not resume and cfg.backbone.startswith("efficientnet_"):
            from sixd_models.efficientnet import stride4_blocks
            kw["freeze_blocks"] = stride4_blocks(cfg.backbone)
        if resume:                              # stage2.pt's settings for --stage 2 when there is one
            src = out / "stage2.pt" if stage == "2" and (out / "stage2.pt").exists() else out / "stage1.pt"
            tc = resumed_config(src, tc) if src.exists() else tc
        tc = replace(tc, **kw, **machine_options(device, workers, bf16))
        metas = [object_meta(models_dir, o) for o in ids]
        recipe = {"config": cfg.name, "data": [str(d) for d in data], "hardware": _hardware()}
        out.mkdir(parents=True, exist_ok=True)
        kp_path = out / "keypoints.json"
        saved = json.loads(kp_path.read_text()) if kp_path.exists() else {}
        if isinstance(saved, list):                      # one-object runs of the first format
            saved = {str(ids[0]): saved}
        if init_from is not None and init_from.is_dir():   # its heatmap head is for its own keypoints
            from sixd_infer.bundle import read_manifest
            saved.update({str(o.obj_id): np.asarray(o.keypoints_3d).tolist() for o in read_manifest(init_from).objects})
        elif init_from is not None:                         # a checkpoint's: its own keypoints, likewise
            ck = tr.load_checkpoint(init_from)
            theirs = [int(o) for o in ck.get("obj_ids", [ck.get("obj_id")])]
            kps = np.asarray(ck["keypoints_3d"], np.float64).reshape(len(theirs), -1, 3)
            saved.update({str(o): k.tolist() for o, k in zip(theirs, kps) if o in ids and len(k) == cfg.n_keypoints})
        for o, m in zip(ids, metas):
            if len(saved.get(str(o), [])) != cfg.n_keypoints:
                mesh = load_mesh(Path(m["model_path"]))
                saved[str(o)] = surface_keypoints(mesh.vertices, mesh.faces, cfg.n_keypoints, seed=tc.seed).round(5).tolist()
        kp_path.write_text(json.dumps(saved))
        kp = np.array([saved[str(o)] for o in ids])
        with _progress() as pg:
            cb = _loss_callback(pg)
            if stage in ("1", "all"):
                tr.stage1(out, data, ids, kp, cfg, tc, metas, progress=cb, recipe=recipe, init_from=init_from)
            if stage in ("2", "all"):
                tr.stage2(out, data, tc, progress=cb, step_anchor=step_anchor,
                          init_from=init_from if init_from is not None and init_from.is_dir() else None)
        console.print(f"checkpoints in {out}")
    run_guarded(go)


def _hardware() -> str:
    from sixd_export.bench import machine_info
    m = machine_info()
    return f"{m['cpu']}, {m['cores']} cores, torch {m['versions']['torch']}"


@app.command()
def average(
    checkpoints: List[Path] = typer.Argument(..., help="stage1.pt (or stage2.pt) files of fine-tunes of one network, "
                                                       "and the network itself (`sixd train DATA --init-from B --lr 0 "
                                                       "--stage1-iters 1`, with the fine-tunes' DATA, --seed, "
                                                       "--occlude and --min-visib, gives a bundle's)."),
    out: Path = typer.Option(..., "--out", help="Run folder to write: stage1.pt, keypoints.json."),
    weights: Optional[str] = typer.Option(None, "--weights", help="Comma-separated weight per checkpoint "
                                          "(default: equal)."),
):
    """Average the initializer weights of fine-tunes of one network (WiSE-FT): out/stage1.pt, which
    `sixd train --stage 2 --out OUT` and `sixd export` take as any run's."""
    def go():
        _need_train_extra()
        from sixd_models.train import average_initializers
        for c in checkpoints:
            if not c.is_file():
                raise SixdError(f"checkpoint {c} not found")
        if (out / "stage1.pt").exists():
            raise SixdError(f"{out} already holds stage1.pt: choose another --out")
        try:
            w = [1.0] * len(checkpoints) if weights is None else [float(x) for x in weights.split(",")]
        except ValueError:
            raise SixdError(f"--weights {weights!r}: give one number per checkpoint, comma-separated") from None
        path = average_initializers(checkpoints, w, out)
        console.print(f"averaged {len(checkpoints)} checkpoints into {path}")
    run_guarded(go)


@app.command("export")
def export_cmd(
    checkpoint: Path = typer.Argument(..., help="stage2.pt from `sixd train`."),
    out: Path = typer.Option(..., "--out", help="Bundle folder to write (one bundle for every object of the network)."),
    accuracy: Optional[Path] = typer.Option(None, "--accuracy",
                                            help="JSON of measured accuracy for the manifest, keyed by object name."),
    default_mode: str = typer.Option("diffusion", "--default-mode",
                                     help="diffusion or heatmap: what predict runs when not told."),
    translation: Optional[str] = typer.Option(None, "--translation",
                                              help="pnp or size_head (default: size_head when the network has one)."),
    views: int = typer.Option(1, "--views", help="Heatmap path's test-time views: 1, 3, 7 or 11 (roi.view_boxes)."),
):
    """Export three ONNX graphs + manifest; fails if onnxruntime does not reproduce torch (1e-4)."""
    def go():
        _need_train_extra()
        from sixd_export.onnx_export import export_bundle
        acc = json.loads(accuracy.read_text()) if accuracy else None
        m = export_bundle(checkpoint, out, accuracy=acc, default_mode=default_mode, translation=translation,
                          views=views)
        worst = max(v for r in m.parity.values() for v in r.values())
        names = ", ".join(o.obj_name for o in m.objects)
        console.print(f"bundle for {names} written to {out} (parity max abs diff {worst:.1e})")
    run_guarded(go)


@app.command("train-detector")
def train_detector_cmd(
    data: List[Path] = typer.Argument(..., help="Dataset roots with BOP scenes (from `sixd synth ... --per-image 6 "
                                                "--poses tabletop`)."),
    obj: List[str] = typer.Option(..., "--obj", help="Object(s) to detect; repeat for several (one heatmap each)."),
    models_dir: Path = typer.Option(..., "--models-dir", help="BOP models folder (models_info.json: the objects)."),
    out: Path = typer.Option(..., "--out", help="Run folder: detector.pt, log.jsonl."),
    config: str = typer.Option("lite", "--config", help="lite, tiny or a JSON file."),
    iters: Optional[int] = typer.Option(None, "--iters", help="Training iterations (default 8000)."),
    batch: Optional[int] = typer.Option(None, "--batch", help="Images per batch (default 16)."),
    lr: Optional[float] = typer.Option(None, "--lr"),
    box: Optional[str] = typer.Option(None, "--box", help="Training boxes: visib (visible part, the default) or obj "
                                                           "(whole object)."),
    checkpoint_every: Optional[int] = typer.Option(None, "--checkpoint-every"),
    threads: int = typer.Option(2, "--threads"),
    seed: Optional[int] = typer.Option(None, "--seed", help="Random seed (default 0; a resumed run keeps its own)."),
    resume: bool = typer.Option(False, "--resume",
                                help="Continue the run in --out from its detector.pt (same objects and config, "
                                     "its own settings unless given again)."),
    bf16: Optional[bool] = typer.Option(None, "--bf16/--no-bf16",
                                        help="bfloat16 autocast (default: on where the CPU has AMX-BF16)."),
    device: str = typer.Option("cpu", "--device", help=DEVICE_HELP),
    workers: int = typer.Option(1, "--workers", help=WORKERS_HELP),
    init_from: Optional[Path] = typer.Option(None, "--init-from",
                                             help="Start a new run from a detector bundle folder (its ONNX graph "
                                                  "mapped back to torch) instead of the ImageNet backbone."),
):
    """Train the CenterNet detector (EfficientNet-Lite0, ImageNet) on synthetic scenes; checkpoints to
    RUN/detector.pt. A run folder that already holds detector.pt is continued with --resume and
    refused without it."""
    def go():
        _need_train_extra()
        from sixd_infer.objects import resolve_obj
        from sixd_models.detector import get_detector_config
        from sixd_models.detector_train import CHECKPOINT, DetectorTrainConfig, check_resumable_detector, train_detector
        from sixd_models.train import load_checkpoint
        ids = list(dict.fromkeys(resolve_obj(o) for o in obj))
        cfg = get_detector_config(config)
        if box not in (None, "visib", "obj"):
            raise SixdError(f"--box {box!r}: use visib (the visible part) or obj (the whole object)")
        for o in ids:
            object_meta(models_dir, o)                   # every object is in models_info.json
        ck = out / CHECKPOINT
        _check_run_folder(out, [ck] if ck.exists() else [], [CHECKPOINT], resume)
        if resume:
            check_resumable_detector(load_checkpoint(ck), ids, cfg, ck)
        if init_from is not None and not (init_from / "manifest.json").is_file():
            raise SixdError(f"--init-from {init_from}: not a detector bundle folder (no manifest.json)")
        if resume and init_from is not None:
            raise SixdError("--resume continues a run from its own checkpoint; --init-from starts a new one: "
                            "give one of them")
        kw = {k: v for k, v in dict(iters=iters, batch_size=batch, lr=lr, checkpoint_every=checkpoint_every).items()
              if v is not None}
        for k, v in kw.items():
            if v <= 0:
                raise SixdError(f"--{k.replace('_size', '').replace('_', '-')} must be > 0, got {v}")
        tc = DetectorTrainConfig(threads=threads)
        tc = replace(resumed_config(ck, tc) if resume else tc, **kw,
                     **{k: v for k, v in dict(seed=seed, box=box).items() if v is not None},
                     **machine_options(device, workers, bf16))
        recipe = {"config": cfg.name, "data": [str(d) for d in data], "hardware": _hardware()}
        with _progress() as pg:
            cb = _loss_callback(pg)
            train_detector(out, data, ids, cfg, tc, progress=cb, recipe=recipe, init_from=init_from)
        console.print(f"detector checkpoint in {out / CHECKPOINT}")
    run_guarded(go)


def _input_size(text: str | None) -> tuple[int, int] | None:
    """'WxH' -> (W, H) px, or None; a SixdError naming the form otherwise."""
    if text is None:
        return None
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise SixdError(f"--input-size must be WIDTHxHEIGHT in px, e.g. 448x336, got {text!r}")
    return int(parts[0]), int(parts[1])


@app.command("export-detector")
def export_detector_cmd(
    checkpoint: Path = typer.Argument(..., help="detector.pt from `sixd train-detector`."),
    out: Path = typer.Option(..., "--out", help="Detector bundle folder to write."),
    accuracy: Optional[Path] = typer.Option(None, "--accuracy",
                                            help="JSON of measured accuracy for the manifest, keyed by object name."),
    score_threshold: float = typer.Option(0.1, "--score-threshold", help="Lowest score the runtime reports."),
    nms_iou: float = typer.Option(0.5, "--nms-iou", help="Overlap above which NMS drops the lower box."),
    max_per_object: int = typer.Option(10, "--max-per-object", help="Boxes per object and image."),
    input_size: Optional[str] = typer.Option(None, "--input-size",
                                             help="WxH px of the graph's input (multiples of 16) if not the trained "
                                                  "one, e.g. 448x336: the same weights see the photo larger."),
):
    """Export detector.onnx + manifest (a detector bundle); fails if onnxruntime does not reproduce torch (1e-4)."""
    def go():
        _need_train_extra()
        from sixd_export.detector_export import export_detector
        acc = json.loads(accuracy.read_text()) if accuracy else None
        m = export_detector(checkpoint, out, accuracy=acc, score_threshold=score_threshold, nms_iou=nms_iou,
                            max_per_object=max_per_object, input_size=_input_size(input_size))
        worst = max(v for r in m.parity.values() for k, v in r.items() if k != "peak_mismatch")
        names = ", ".join(o.obj_name for o in m.objects)
        console.print(f"detector for {names} written to {out} (parity max abs diff {worst:.1e})")
    run_guarded(go)


@app.command()
def quantize(
    bundle: Path = typer.Argument(..., help="fp32 bundle folder (a pose bundle or a detector)."),
    out: Path = typer.Option(..., "--out", help="int8 bundle folder to write."),
    data: List[Path] = typer.Option(..., "--data", help="Synthetic BOP data for calibration (from `sixd synth`)."),
    n_calib: int = typer.Option(64, "--n-calib", help="Calibration ROIs (a detector: photos)."),
    denoiser: bool = typer.Option(True, "--denoiser/--initializer-only",
                                  help="Also int8 matmuls in the encoder and step graphs (dynamic)."),
    accuracy: Optional[Path] = typer.Option(None, "--accuracy",
                                            help="JSON of the int8 bundle's measured accuracy, keyed by object name."),
    reduce_range: bool = typer.Option(False, "--reduce-range",
                                      help="7-bit weights: for CPUs without VNNI (AVX2), whose int8 kernels saturate."),
):
    """int8 bundle: static QDQ initializer calibrated on synthetic ROIs; dynamic int8 denoiser matmuls.
    A detector bundle: static QDQ detector graph calibrated on --n-calib synthetic photos."""
    def go():
        _need_train_extra()
        from sixd_export.quantize import quantize_bundle, quantize_detector
        from sixd_infer.bundle import is_detector_bundle
        acc = json.loads(accuracy.read_text()) if accuracy else None
        if is_detector_bundle(bundle):
            quantize_detector(bundle, out, data, n_calib, accuracy=acc, reduce_range=reduce_range)
            console.print(f"int8 detector written to {out}")
            return
        quantize_bundle(bundle, out, data, n_calib, denoiser, accuracy=acc, reduce_range=reduce_range)
        console.print(f"int8 bundle written to {out}")
    run_guarded(go)
