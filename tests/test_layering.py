"""The package's imports point down: nothing below the CLI imports it, and the lower layers never
import the experiments (read from the source with `ast`, so lazy imports count too)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "trajbench"
#: ``python -m trajbench`` is the CLI's own entry point, the one module outside cli/ that runs it
CLI_ENTRY_POINTS = ("__main__.py",)
#: folders that must not import trajbench.experiments
BELOW_EXPERIMENTS = ("engine", "evaluation", "data", "features", "metrics")


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant)):
            names.add(str(node.args[0].value))
    return names


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        yield path.relative_to(PACKAGE), _imports(path)


def _hits(names: set[str], package: str) -> list[str]:
    return sorted(n for n in names if n == package or n.startswith(package + "."))


def test_nothing_outside_cli_imports_cli():
    offenders = {str(rel): _hits(names, "trajbench.cli") for rel, names in _modules()
                 if rel.parts[0] != "cli" and str(rel) not in CLI_ENTRY_POINTS
                 and _hits(names, "trajbench.cli")}
    assert offenders == {}


def test_lower_layers_do_not_import_experiments():
    offenders = {str(rel): _hits(names, "trajbench.experiments") for rel, names in _modules()
                 if rel.parts[0] in BELOW_EXPERIMENTS and _hits(names, "trajbench.experiments")}
    assert offenders == {}


def test_the_checker_sees_lazy_imports(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from trajbench.cli.options import parse_value\n"
                     "    import importlib\n    importlib.import_module('trajbench.cli')\n")
    assert _hits(_imports(probe), "trajbench.cli") == ["trajbench.cli", "trajbench.cli.options",
                                                       "trajbench.cli.options.parse_value"]


def test_the_cli_imports_in_a_fresh_interpreter_without_torch():
    code = ("import sys, trajbench.cli as c; c.build_parser(); "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                         text=True).stdout
    assert out.strip() == "False"
