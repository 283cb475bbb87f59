"""The package list in pyproject.toml names every library package, and factors/ installs as
hiball_graph.factors (no generic top-level package)."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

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


@pytest.mark.slow
def test_the_built_wheel_installs_and_calibrates_in_a_clean_venv(tmp_path):
    """``pip wheel`` the project, install it with its dependencies (the tested versions of
    constraints.txt) into a virtual environment without the system's site-packages, then run
    ``hiball --version`` and a small simulate + calibrate from outside the repository."""
    import subprocess
    import sys

    def run(*cmd, cwd=tmp_path, timeout=1200):
        r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)
        assert r.returncode == 0, f"{cmd}\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
        return r

    wheels = tmp_path / "wheels"
    run(sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(ROOT))
    (wheel,) = wheels.glob("hiball_graph-*.whl")
    import zipfile

    names = zipfile.ZipFile(wheel).namelist()
    assert any(n.startswith("hiball_graph/factors/") for n in names)
    assert not any(n.startswith("factors/") for n in names)  # no generic top-level package
    venv = tmp_path / "venv"
    run(sys.executable, "-m", "venv", str(venv))  # without --system-site-packages
    py = venv / "bin" / "python"
    run(str(py), "-m", "pip", "install", "-q", "-c", str(ROOT / "constraints.txt"), str(wheel))
    hiball = str(venv / "bin" / "hiball")
    out = run(hiball, "--version").stdout
    from hiball_graph import __version__

    assert out.strip() == f"hiball-graph {__version__}"
    where = run(str(py), "-c", "import hiball_graph; print(hiball_graph.__file__)").stdout
    assert str(venv) in where  # the installed copy, not this checkout
    args = ["--rows", "12", "--strips", "4", "--positions", "14", "--readings", "20", "-q"]
    run(hiball, "simulate", "campaign", "-o", "camp", *args)
    r = run(hiball, "calibrate", "camp", "-o", "cal", "--no-rrd", "-q")
    assert "usable: converged" in r.stdout
    assert (tmp_path / "cal" / "ceiling.csv").stat().st_size > 1000
