"""`sixd eval RESULTS.csv --dataset ROOT`: ADD(-S) at 0.1 d and PoseCNN AUCs of a BOP results file."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from sixd_infer.errors import SixdError


def _fmt(x: float) -> str:
    return "-" if x != x else f"{x:.1f}"  # nan -> "-"


def results_table(report: dict, title: str = "") -> Table:
    """A rich table of an :func:`sixd_infer.bop.evaluate.evaluate` report (percentages)."""
    table = Table(title=title or None, show_footer=False)
    table.add_column("object")
    table.add_column("id", justify="right")
    table.add_column("metric")
    table.add_column("targets", justify="right")
    table.add_column("no est.", justify="right")
    table.add_column("ADD(-S) 0.1d %", justify="right")
    table.add_column("AUC ADD-S %", justify="right")
    table.add_column("AUC ADD(-S) %", justify="right")
    table.add_column("rot < 30° %", justify="right")
    for obj_id, o in report["objects"].items():
        table.add_row(o["name"], obj_id, o["metric"], str(o["n_targets"]), str(o["n_missing"]),
                      _fmt(o["add_s_01d"]), _fmt(o["auc_adds"]), _fmt(o["auc_add_s"]), _fmt(o["rot_lt30"]))
    m = report["mean"]
    table.add_section()
    table.add_row(f"[bold]mean of {m['n_objects']}[/bold]", "", "", str(m["n_targets"]), "",
                  f"[bold]{_fmt(m['add_s_01d'])}[/bold]", f"[bold]{_fmt(m['auc_adds'])}[/bold]",
                  f"[bold]{_fmt(m['auc_add_s'])}[/bold]", f"[bold]{_fmt(m['rot_lt30'])}[/bold]")
    return table


def eval_command(
    results: Path = typer.Argument(..., help="BOP results CSV (scene_id,im_id,obj_id,score,R,t,time)."),
    dataset: Path = typer.Option(..., "--dataset", help="BOP dataset root (camera.json, models/, test/)."),
    targets: Optional[Path] = typer.Option(
        None, "--targets", help="Targets JSON (default: DATASET/test_targets_bop19.json)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the numbers to this JSON file."),
    objects: Optional[str] = typer.Option(
        None, "--objects", help="Objects to evaluate, names or ids, comma-separated (default all)."),
    max_points: Optional[int] = typer.Option(
        None, "--max-points", min=1,
        help="Subsample model vertices to at most N for speed (default: all vertices)."),
) -> None:
    """Evaluate a BOP results CSV: ADD(-S) recall at 0.1 d (ADD-S for symmetric objects) and the
    PoseCNN AUC (0-10 cm) of ADD-S and ADD(-S), per object and averaged over objects."""
    from sixd_infer.bop.evaluate import evaluate

    console = Console()
    err = Console(stderr=True)
    try:
        if err.is_terminal:
            with Progress(TextColumn("evaluating"), BarColumn(), MofNCompleteColumn(),
                          TextColumn("targets"), TimeRemainingColumn(), console=err,
                          transient=True) as bar:
                task = bar.add_task("eval", total=None)
                report = evaluate(results, dataset, targets=targets, objects=objects,
                                  max_points=max_points,
                                  progress=lambda done, total: bar.update(
                                      task, completed=done, total=total))
        else:
            report = evaluate(results, dataset, targets=targets, objects=objects,
                              max_points=max_points)
        if json_out is not None:
            try:
                json_out.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
            except OSError as e:
                raise SixdError(f"cannot write {json_out}: {e}") from None
    except SixdError as e:
        err.print(f"[red]error:[/red] {escape(str(e))}", soft_wrap=True)
        raise typer.Exit(1)
    meta = report["meta"]
    console.print(results_table(report, title=f"{escape(str(results))} on {escape(str(dataset))}"))
    console.print(f"{meta['n_targets_evaluated']} targets in {meta['n_images_evaluated']} images, "
                  f"{meta['n_estimates_used']} of {meta['n_estimates']} estimates used; "
                  "correct when error < 0.1 x diameter; AUC over 0-100 mm.")
    for note in meta["notes"]:
        console.print(f"[yellow]note:[/yellow] {escape(note)}", soft_wrap=True)
    if json_out is not None:
        console.print(f"wrote {escape(str(json_out))}")
