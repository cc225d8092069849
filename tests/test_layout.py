"""The direction of imports: the runtime package `sixd_infer` never imports torch, onnx or the
training / export / CLI packages, so a program that embeds it needs only its own dependencies."""
import ast
import subprocess
import sys
from pathlib import Path

RUNTIME = Path(__file__).resolve().parents[1] / "sixd_infer"
FORBIDDEN = ("torch", "onnx", "sixd_models", "sixd_export", "sixd_cli", "typer", "rich")


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


def test_runtime_sources_import_nothing_of_the_torch_side():
    bad = {str(p.relative_to(RUNTIME)): sorted(_imports(p) & set(FORBIDDEN)) for p in RUNTIME.rglob("*.py")}
    assert not {k: v for k, v in bad.items() if v}


def test_importing_every_runtime_module_loads_no_torch_side_package():
    mods = sorted({".".join(("sixd_infer",) + p.relative_to(RUNTIME).with_suffix("").parts).replace(".__init__", "")
                   for p in RUNTIME.rglob("*.py")})
    code = (f"import importlib, sys\nfor m in {mods!r}: importlib.import_module(m)\n"
            f"print(sorted(m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]", out
