"""The README's "Using it" block runs as written, so that it cannot rot.

- ``test_readme_sequence_at_reduced_sizes`` (default suite): the block's commands, parsed from
  README.md itself, run in order through ``hiball_graph.cli.main`` in a temporary directory, with
  size options substituted (``REDUCED``: a 14 x 5 ceiling, 40 validation poses, a 2 s stream, a
  1.5 deg goniometer step, intrinsics without the model comparison, the recording and the
  distortion rounds, which tests/test_intrinsics_cli.py covers). Every command must exit 0, and the stream tracked on the
  map calibrated from the campaign must stay close to the truth.
- ``test_readme_sequence_end_to_end_in_a_clean_clone`` (slow): ``git clone`` of this repository
  (its committed state), the package built and installed from the clone (``pip install --target``,
  not editable), then the block itself run by bash in the clone at full size; it prints every
  command's output. The clone does not run its own ``make setup``: that installs Debian packages
  and the whole dependency set from the registry (minutes, network), which
  tests/test_packaging.py already does for the built wheel; here ``.venv`` in the clone links to
  this environment (same tested dependency versions) and ``PYTHONPATH`` puts the clone's build
  first, which the test checks. ``HIBALL_README_TIMEOUT`` (s, default 3600) bounds the run.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# command (the words after `hiball`) -> options to set: value, or None for a flag
REDUCED: dict[str, dict[str, str | None]] = {
    "plan": {"--rows": "14", "--strips": "5"},
    "simulate campaign": {"--rows": "14", "--strips": "5", "--readings": "20"},
    "simulate validation": {"--poses": "40", "--readings": "20"},
    "simulate trajectory": {"--duration": "2"},
    "simulate goniometer": {"--step-deg": "1.5"},
    "intrinsics": {"--no-compare": None, "--no-rrd": None, "--distortion-iterations": "0"},
}


def readme_block(text: str) -> str:
    """The first ```sh block of the README's "## Using it" section."""
    section = text[text.index("## Using it") :]
    match = re.search(r"```sh\n(.*?)```", section, flags=re.S)
    assert match, "README: no ```sh block under '## Using it'"
    return match.group(1)


def readme_commands(text: str) -> list[list[str]]:
    """The block's `hiball` commands as argv lists (comments dropped, the venv activation
    skipped); any other line is an error, so the test notices a new kind of step."""
    commands = []
    for line in readme_block(text).splitlines():
        words = shlex.split(line, comments=True)
        if not words or words[:2] == [".", ".venv/bin/activate"]:
            continue
        assert words[0] == "hiball", f"README: unexpected step {line!r}"
        commands.append(words[1:])
    return commands


def reduce(argv: list[str]) -> list[str]:
    """``argv`` with the ``REDUCED`` options of its command set (replaced or appended)."""
    key = " ".join(argv[:2]) if argv[0] == "simulate" else argv[0]
    out = list(argv)
    for opt, value in REDUCED.get(key, {}).items():
        if "--scene" in out and opt in ("--rows", "--strips"):
            continue  # the scene's layout
        if opt in out:
            i = out.index(opt)
            if value is not None:
                out[i + 1] = value
        else:
            out += [opt] if value is None else [opt, value]
    return out


def test_readme_commands_parse():
    commands = readme_commands((ROOT / "README.md").read_text())
    kinds = [c[0] if c[0] != "simulate" else " ".join(c[:2]) for c in commands]
    for needed in ("calibrate", "validate", "track", "simulate trajectory", "intrinsics"):
        assert needed in kinds
    # the validation set and the stream live under the campaign's ceiling
    for kind in ("validation", "trajectory"):
        (cmd,) = [c for c in commands if c[:2] == ["simulate", kind]]
        assert "--scene" in cmd
    assert reduce(["simulate", "campaign", "-o", "x", "--rows", "35"])[4:6] == ["--rows", "14"]
    assert "--rows" not in reduce(["simulate", "campaign", "-o", "x", "--scene", "y"])


def test_readme_sequence_at_reduced_sizes(tmp_path, monkeypatch, capsys):
    from hiball_graph.cli import main

    monkeypatch.chdir(tmp_path)
    for argv in readme_commands((ROOT / "README.md").read_text()):
        argv = reduce(argv)
        try:
            rc = main([*argv, "-q"] if argv != ["--help"] else argv)
        except SystemExit as e:  # --help
            rc = e.code
        out = capsys.readouterr()
        assert rc == 0, f"hiball {' '.join(argv)}: exit {rc}\n{out.out[-1500:]}\n{out.err[-1500:]}"
    track = json.loads((tmp_path / "runs/track/summary.json").read_text())
    e = track["errors_vs_truth"]
    # 14 x 5 ceiling, 22 planned positions: a calibrated map good to ~0.3 mm gives ~0.5-1 mm
    # on a 2 s stream; a map of another ceiling (the failure this guards) gives > 10 mm
    assert e["rms_pos_mm"] < 3.0 and track["tracker"]["usable"]
    assert track["tracker"]["gated"] < 0.2 * track["sightings"]


def _run(cmd, cwd, env=None, timeout=1800):
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{cmd}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r.stdout


@pytest.mark.slow
def test_readme_sequence_end_to_end_in_a_clean_clone(tmp_path):
    clone = tmp_path / "clone"
    _run(["git", "clone", "-q", "--no-hardlinks", str(ROOT), str(clone)], tmp_path)
    head = _run(["git", "rev-parse", "HEAD"], ROOT).strip()
    _run(["git", "checkout", "-q", head], clone)
    site = tmp_path / "site"
    pip = [
        sys.executable,
        "-m",
        "pip",
        "install",
        "-q",
        "--no-deps",
    ]  # builds with setuptools >= 77
    _run([*pip, "--target", str(site), str(clone)], tmp_path)
    (clone / ".venv").symlink_to(sys.prefix)
    env = {k: v for k, v in os.environ.items() if k != "VIRTUAL_ENV"}
    env["PYTHONPATH"] = str(site)
    where = _run(
        [
            str(Path(sys.prefix) / "bin" / "python"),
            "-c",
            "import hiball_graph, hiball_graph.factors.projection as p; "
            "print(hiball_graph.__file__); print(p.__file__)",
        ],
        tmp_path,  # as the `hiball` script sees it (not the clone's sources through the cwd)
        env,
    )
    assert all(line.startswith(str(site)) for line in where.split()), where
    script = "set -eu\n" + readme_block((clone / "README.md").read_text())
    timeout = float(os.environ.get("HIBALL_README_TIMEOUT", "3600"))
    out = _run(["bash", "-x", "-c", script], clone, env, timeout=timeout)
    print(out)
    track = json.loads((clone / "runs/track/summary.json").read_text())
    e = track["errors_vs_truth"]
    print(
        f"README sequence: track on the calibrated map: RMS {e['rms_pos_mm']:.3f} mm / "
        f"{e['rms_rot_deg']:.4f} deg, {track['tracker']['gated']} of {track['sightings']} "
        "sightings gated"
    )
    assert track["tracker"]["usable"] and e["rms_pos_mm"] < 1.5
