"""The ``hiball`` command's manners: --version, -q/-v everywhere, help and defaults for every
option, one spelling per concept, progress on stderr, one-line errors with the right exit code
and never a traceback."""

from __future__ import annotations

import argparse
import types

import numpy as np
import pytest

from hiball_graph import __version__, cli
from hiball_graph.cli import main

WRITERS = (
    "simulate",
    "calibrate",
    "validate",
    "compare",
    "track",
    "intrinsics",
    "plan",
    "capture",
    "record",
)


def _leaf_parsers() -> dict[str, argparse.ArgumentParser]:
    parser, _ = cli.build_parser()
    out = {}

    def walk(p: argparse.ArgumentParser, name: str) -> None:
        subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            out[name] = p
            return
        for key, child in subs[0].choices.items():
            walk(child, f"{name} {key}".strip())

    walk(parser, "")
    return out


LEAVES = _leaf_parsers()


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"hiball-graph {__version__}"


def test_the_leaf_commands_are_all_there():
    assert set(LEAVES) == {
        "simulate campaign",
        "simulate validation",
        "simulate trajectory",
        "simulate goniometer",
        "calibrate",
        "validate",
        "compare",
        "track",
        "intrinsics",
        "check",
        "plan",
        "capture",
        "record",
    }


@pytest.mark.parametrize("name", sorted(LEAVES))
def test_every_option_has_help_and_shows_its_default(name):
    p = LEAVES[name]
    options = {s for a in p._actions for s in a.option_strings}
    assert {"-q", "--quiet", "-v", "--verbose"} <= options, name
    text = p.format_help()
    for a in p._actions:
        if isinstance(a, argparse._HelpAction):
            continue
        assert a.help and a.help.strip(), f"{name}: {a.dest} has no help"
        if not a.option_strings:
            continue
        shown = p._get_formatter()._expand_help(a) if a.help else ""
        if not any(a.default is x for x in (None, False, argparse.SUPPRESS)):  # 0 is shown
            assert "(default: " in shown, f"{name}: {a.option_strings[0]} hides its default"
        elif a.default is None and not a.required and a.nargs != 0:
            # no default value: the help says what happens without the option
            assert "default" in a.help or "unused" in a.help, (name, a.option_strings[0])
    assert "SP" + "EC" not in text and "§1" not in text, name


@pytest.mark.parametrize("name", sorted(LEAVES))
def test_one_spelling_per_concept(name):
    p = LEAVES[name]
    by_flag = {s: a for a in p._actions for s in a.option_strings}
    assert "--no-rerun" not in by_flag and "--quiet" in by_flag
    assert "--true-head" not in by_flag and "--head-model" not in by_flag
    if "--head" in by_flag:  # a head-model file everywhere, never a choice
        assert by_flag["--head"].choices is None and by_flag["--head"].metavar == "FILE", name
    if name.split()[0] in WRITERS:
        out = by_flag["--out"]
        assert out.metavar == "DIR" and "-o" in out.option_strings, name
        assert "--overwrite" in by_flag, name
    if "--out" in by_flag and "rrd" in p.format_help():
        assert "--no-rrd" in by_flag or name == "plan", name


def test_progress_goes_to_stderr_and_quiet_silences_it(tmp_path, capsys):
    out = tmp_path / "camp"
    argv = ["simulate", "campaign", "-o", str(out), "--rows", "12", "--strips", "4"]
    assert main([*argv, "--positions", "14", "--readings", "20"]) == 0
    captured = capsys.readouterr()
    assert "poses" in captured.out and "[" in captured.err  # result on stdout, progress stderr
    cal = ["calibrate", str(out), "--covariance", "none", "--no-plots", "--no-rrd"]
    assert main([*cal, "-o", str(tmp_path / "a")]) == 0
    captured = capsys.readouterr()
    assert "iteration 0: cost" in captured.err and "iteration 0: cost" not in captured.out
    assert "grade" in captured.out
    assert main([*cal, "-o", str(tmp_path / "b"), "-q"]) == 0
    captured = capsys.readouterr()
    assert captured.err == "" and "grade" in captured.out
    assert main([*cal, "-o", str(tmp_path / "c"), "-v"]) == 0
    assert capsys.readouterr().err.count("iteration") > 2  # every iteration


def test_progress_bars_only_on_a_terminal(monkeypatch):
    from hiball_graph.commands.common import show_bars

    args = argparse.Namespace(quiet=False)
    monkeypatch.setattr("sys.stderr", types.SimpleNamespace(isatty=lambda: False))
    assert not show_bars(args)
    monkeypatch.setattr("sys.stderr", types.SimpleNamespace(isatty=lambda: True))
    assert show_bars(args) and not show_bars(argparse.Namespace(quiet=True))


def test_plan_on_a_tiny_ceiling_is_a_clean_refusal(tmp_path, capsys):
    assert main(["plan", "-o", str(tmp_path / "p"), "--rows", "4", "--strips", "2", "-q"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "too small" in err and "Traceback" not in err
    assert not (tmp_path / "p").exists()


@pytest.mark.parametrize(
    ("exc", "code", "words"),
    [
        (RuntimeError("Indeterminant linear system detected\nwhile working on (Symbol: l7)"), 1,
         "solver failed on"),
        (np.linalg.LinAlgError("SVD did not converge"), 1, "solver failed on"),
        (OverflowError("cannot convert float infinity to integer"), 1, "solver failed on"),
        (TypeError("unsupported operand"), 1, "internal error on"),
        (ValueError("x.csv, line 3, field 'u': bad"), 2, "error: x.csv, line 3"),
    ],
)  # fmt: skip
def test_failures_are_one_line_with_the_input_named(exc, code, words, monkeypatch, capsys):
    from hiball_graph.commands import compare

    def boom(args):
        raise exc

    monkeypatch.setattr(compare, "run", boom)
    assert main(["compare", "maps/a.csv", "maps/b.csv"]) == code
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and words in err and "Traceback" not in err
    if code == 1:
        assert "maps/a.csv" in err  # which input it was working on


def test_verbose_shows_the_traceback_of_an_internal_error(monkeypatch, capsys):
    from hiball_graph.commands import compare

    def boom(args):
        raise KeyError("oops")

    monkeypatch.setattr(compare, "run", boom)
    assert main(["compare", "a.csv", "b.csv", "-v"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "internal error" in err.splitlines()[-1]


def test_a_short_stream_prints_no_nan(tmp_path, capsys):
    """0.3 s of tracking ends before the settling time: no 'RMS nan mm', a plain sentence."""
    sim = tmp_path / "traj"
    assert main(["simulate", "trajectory", "-o", str(sim), "--duration", "0.3", "-q"]) == 0
    ceiling = sim / "truth" / "reference_ceiling.csv"
    argv = ["track", str(sim), "--ceiling", str(ceiling), "--method", "scaat", "--no-rrd"]
    rc = main([*argv, "-o", str(tmp_path / "t"), "-q"])
    out = capsys.readouterr().out
    assert rc in (0, 1) and "nan" not in out.lower()
    assert "no estimate after the settling time" in out
