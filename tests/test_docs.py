"""The repository describes itself: no pointer to files outside it (the specification the project
was started from is not shipped) and no section numbers of it; docs/system.md is the description."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WHERE = ("README.md", "docs", "hiball_graph", "tools", "factors", "datasets/README.md", "tests")
FORBIDDEN = re.compile(r"SPEC|shared/|\.\./shared")


def _files():
    for w in WHERE:
        p = ROOT / w
        paths = [p] if p.is_file() else sorted(p.rglob("*"))
        for f in paths:
            if f.is_file() and f.suffix in (".md", ".py", ".sh", ".toml", ".txt"):
                if f.name == "test_docs.py" or "__pycache__" in f.parts:
                    continue
                yield f


def test_no_reference_to_a_specification_outside_the_repository():
    hits = []
    for f in _files():
        for n, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1):
            if FORBIDDEN.search(line) and "FORBIDDEN" not in line:
                hits.append(f"{f.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not hits, "\n".join(hits)


def test_the_system_description_is_in_the_repository():
    text = (ROOT / "docs" / "system.md").read_text(encoding="utf-8")
    for heading in (
        "## Frames and units",
        "## The head",
        "## The LEPD measurement",
        "## The ceiling",
        "## Online tracking",
        "## Ceiling calibration",
        "## Intrinsic calibration",
        "## Inputs, outputs and refusals",
    ):
        assert heading in text
    # every docs/system.md topic cited in the code names a section that exists
    topics = {"frames", "head", "LEPD", "ceiling", "tracking", "calibration", "validation"}
    topics |= {"intrinsics", "defaults", "library notes"}
    for f in _files():
        for m in re.finditer(r"docs/system\.md: ([A-Za-z ,]+)", f.read_text(encoding="utf-8")):
            cited = [t.strip() for t in m.group(1).split(",")]
            assert any(t in topics for t in cited), (f, m.group(0))
