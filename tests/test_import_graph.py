"""The packages' import graph, read from their source with ``ast``: ``ncpa_gym`` at the bottom,
``baselines`` and ``po4ncpa_agent`` above it, ``benchmarks`` on top, and no cycle.

Every import counts, at module level or inside a function, and so does a module named in a string
for ``importlib`` (``"package.module:attr"`` or ``import_module("package.module")``)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ncpa_gym", "baselines", "po4ncpa_agent", "benchmarks")
#: what each package may import; a package not named here may not be imported by it
ALLOWED = {
    "ncpa_gym": set(),
    "baselines": {"ncpa_gym"},
    # the tracked-state controller's acquisition is the Fast & Furious algorithm (one way only)
    "po4ncpa_agent": {"ncpa_gym", "baselines"},
    "benchmarks": {"ncpa_gym", "baselines", "po4ncpa_agent"},
}
#: the only modules of ``baselines`` that ``po4ncpa_agent`` imports
PO4NCPA_USES_OF_BASELINES = {"baselines.fast_and_furious"}
_STRING_TARGET = re.compile(rf"^((?:{'|'.join(PACKAGES)})(?:\.\w+)*):\w+$")


def _imported_modules(path: Path) -> set[str]:
    """Absolute names of the modules ``path`` imports (relative imports stay in the package)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            m = _STRING_TARGET.match(node.value)
            if m:
                out.add(m.group(1))
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None))
              in ("import_module", "__import__") and node.args and isinstance(node.args[0], ast.Constant)):
            out.add(str(node.args[0].value))
    return out


def _edges() -> dict[str, dict[str, set[str]]]:
    """package -> imported package -> the imported modules (``package.module``)."""
    graph: dict[str, dict[str, set[str]]] = {p: {} for p in PACKAGES}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            for name in _imported_modules(path):
                top = name.split(".")[0]
                if top in PACKAGES and top != package:
                    graph[package].setdefault(top, set()).add(name)
    return graph


GRAPH = _edges()


def test_the_reader_sees_imports_at_every_level(tmp_path):
    source = ("import baselines.efc\nfrom ncpa_gym.calibration import BenchCalibration\n"
              "def f():\n    from po4ncpa_agent import feedback\n    return feedback\n"
              "LOADERS = {'x': 'benchmarks.registry:make_agent'}\n"
              "def g():\n    import importlib\n    return importlib.import_module('po4ncpa_agent.latent_policy')\n"
              "from .local import thing\n")
    (tmp_path / "m.py").write_text(source, encoding="utf-8")
    names = _imported_modules(tmp_path / "m.py")
    assert {"baselines.efc", "ncpa_gym.calibration", "po4ncpa_agent.feedback", "benchmarks.registry",
            "po4ncpa_agent.latent_policy"} <= names
    assert not any(n.startswith("local") for n in names)
    # and it finds the edges the project has
    assert "po4ncpa_agent" in GRAPH["benchmarks"] and "ncpa_gym" in GRAPH["po4ncpa_agent"]
    assert "ncpa_gym" in GRAPH["baselines"]


@pytest.mark.parametrize("package", PACKAGES)
def test_each_package_imports_only_the_layers_below(package):
    extra = set(GRAPH[package]) - ALLOWED[package]
    assert not extra, {p: sorted(GRAPH[package][p]) for p in extra}


def test_po4ncpa_agent_uses_only_the_fast_and_furious_algorithm_of_baselines():
    used = GRAPH["po4ncpa_agent"].get("baselines", set())
    outside = {name for name in used
               if not any(name == m or name.startswith(m + ".") for m in PO4NCPA_USES_OF_BASELINES)}
    assert not outside
    assert PO4NCPA_USES_OF_BASELINES <= used  # else drop the allowance above


def test_the_package_graph_has_no_cycle():
    done: set[str] = set()

    def visit(package: str, path: tuple[str, ...]) -> None:
        assert package not in path, " -> ".join(path + (package,))
        if package in done:
            return
        for target in GRAPH[package]:
            visit(target, path + (package,))
        done.add(package)

    for package in PACKAGES:
        visit(package, ())
