"""The package list in pyproject.toml names every library package, and factors/ installs as
hiball_graph.factors (no generic top-level package)."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _setuptools_table() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_library_package_is_listed() -> None:
    listed = set(_setuptools_table()["packages"])
    on_disk = {
        ".".join(p.parent.relative_to(ROOT).parts)
        for p in (ROOT / "hiball_graph").rglob("__init__.py")
        if "__pycache__" not in p.parts
    }
    on_disk |= {
        "hiball_graph.factors"
        + "".join("." + s for s in p.parent.relative_to(ROOT / "factors").parts)
        for p in (ROOT / "factors").rglob("__init__.py")
    }
    assert on_disk == listed


def test_factors_install_under_the_project_namespace() -> None:
    table = _setuptools_table()
    assert table["package-dir"]["hiball_graph.factors"] == "factors"
    assert not any(p == "factors" or p.startswith("factors.") for p in table["packages"])
    import hiball_graph.factors.projection as projection

    assert Path(projection.__file__).resolve().parent == ROOT / "factors"
