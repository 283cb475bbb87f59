"""``hiball`` itself: every subcommand is registered, and one whose module fails to import is an
error naming it (not a subcommand silently missing from --help)."""

from __future__ import annotations

import pytest

from hiball_graph import cli


def test_every_subcommand_is_in_the_parser():
    parser, modules = cli.build_parser()
    assert set(modules) == set(cli.SUBCOMMANDS)
    text = parser.format_help()
    assert all(name in text for name in modules)


def test_a_subcommand_that_fails_to_import_is_an_error(monkeypatch):
    monkeypatch.setitem(cli.SUBCOMMANDS, "broken", "no_such_module")
    with pytest.raises(ImportError, match=r"subcommand 'broken'.*no_such_module"):
        cli.build_parser()


def test_an_import_error_inside_a_subcommand_module_is_an_error(monkeypatch):
    import sys

    def boom(name, *args, **kwargs):
        if name == "hiball_graph.commands.plan":
            raise ImportError("No module named 'some_dependency'")
        return real(name, *args, **kwargs)

    real = cli.importlib.import_module
    monkeypatch.setattr(cli.importlib, "import_module", boom)
    monkeypatch.delitem(sys.modules, "hiball_graph.commands.plan", raising=False)
    with pytest.raises(ImportError, match=r"subcommand 'plan'.*some_dependency"):
        cli.build_parser()
