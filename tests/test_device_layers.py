"""The driver and the estimators never import the simulator (its truth stays in the rig): a
static check of every import in hiball_graph/device and hiball_graph/tracking."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "hiball_graph"


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


def test_device_and_estimators_do_not_import_the_simulator():
    bad = []
    for pkg in ("device", "tracking", "calibration"):
        for f in sorted((ROOT / pkg).glob("*.py")):
            hits = [m for m in _imports(f) if m.startswith("hiball_graph.simulate")]
            bad += [f"{f.relative_to(ROOT)}: {m}" for m in hits]
    assert not bad, bad


def test_the_device_layer_does_not_import_estimators_or_commands():
    for f in sorted((ROOT / "device").glob("*.py")):
        for m in _imports(f):
            assert not m.startswith(
                (
                    "hiball_graph.tracking",
                    "hiball_graph.calibration",
                    "hiball_graph.commands",
                    "hiball_graph.viz",
                )
            ), (f, m)
