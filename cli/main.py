"""`sixd` command line: thin over sixd_infer (runtime) and sixd_models / sixd_export (training)."""
from __future__ import annotations

import typer
from rich.console import Console

from sixd_infer.errors import SixdError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="6D-Diff keypoint-diffusion 6D object pose: predict, detect, batch over BOP, evaluate, train, export.")
console = Console()
err_console = Console(stderr=True)


def fail(msg: str, code: int = 1) -> None:
    """One line on stderr; the message is escaped, so brackets from paths or values print as they are."""
    from rich.markup import escape
    err_console.print(f"[bold red]error:[/] {escape(msg)}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def run_guarded(fn, *args, **kw):
    """Call fn; a SixdError (user mistake) becomes a one-line message and exit code 1."""
    try:
        return fn(*args, **kw)
    except SixdError as e:
        fail(str(e))
    except KeyboardInterrupt:
        fail("interrupted", 130)


from . import predict as _predict  # noqa: E402,F401  (commands register themselves on app)
from . import train_cmds as _train  # noqa: E402,F401
from . import diagnose_cmd as _diagnose  # noqa: E402,F401

from .evaluate import eval_command  # noqa: E402

app.command("eval", help="ADD(-S) recall at 0.1 d and AUC of a BOP results CSV.")(eval_command)

from . import bop_cmd as _bop  # noqa: E402,F401
from . import bench_cmd as _bench  # noqa: E402,F401
from . import detect_cmd as _detect  # noqa: E402,F401


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
