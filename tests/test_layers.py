"""The layers of docs/architecture.md hold: no module imports a module of a higher layer (or
the simulator from an estimator), and the library never imports tools/."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# top-level name under hiball_graph -> layer (docs/architecture.md, "Layers")
LAYERS = {
    "geometry": 1,
    "fileio": 1,
    "keys": 1,
    "output": 1,
    "osc": 1,
    "head": 2,
    "kernels": 2,
    "emission": 2,
    "ceiling": 2,
    "bar": 2,
    "lepd": 2,
    "dataset": 2,
    "factors": 3,
    "plausibility": 3,
    "inputs": 3,
    "visibility": 4,
    "resection": 4,
    "validation": 4,
    "validation_report": 4,
    "compare": 4,
    "planning": 4,
    "device": 4,
    "simulate": 5,
    "calibration": 6,
    "tracking": 6,
    "intrinsics": 6,
    "viz": 7,
    "commands": 7,
    "cli": 7,
}
ESTIMATORS = ("calibration", "tracking", "intrinsics")


def _modules():
    """(top-level name, path) of every library module (factors/ installs as factors)."""
    for p in sorted((ROOT / "hiball_graph").rglob("*.py")):
        parts = p.relative_to(ROOT / "hiball_graph").with_suffix("").parts
        if parts[0] != "__init__":
            yield parts[0], p
    for p in sorted((ROOT / "factors").rglob("*.py")):
        yield "factors", p


def _imports(path: Path) -> set[str]:
    """Top-level hiball_graph names a module imports (anywhere in it, lazily or not)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        for n in names:
            parts = n.split(".")
            if parts[0] == "tools":
                out.add("tools")
            if parts[0] == "hiball_graph" and len(parts) > 1 and parts[1] in LAYERS:
                out.add(parts[1])
    return out


def test_every_library_module_has_a_layer():
    assert {name for name, _ in _modules()} <= set(LAYERS)


def test_lower_layers_never_import_higher_ones():
    bad = []
    for name, path in _modules():
        for dep in _imports(path) - {"tools"}:
            if LAYERS[dep] > LAYERS[name]:
                bad.append(f"{path.relative_to(ROOT)} (layer {LAYERS[name]}) imports {dep}")
    assert not bad, bad


def test_estimators_never_import_the_simulator_and_nothing_imports_tools():
    bad = [
        str(path.relative_to(ROOT))
        for name, path in _modules()
        if "tools" in _imports(path) or (name in ESTIMATORS and "simulate" in _imports(path))
    ]
    assert not bad, bad
