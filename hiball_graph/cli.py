"""The ``hiball`` command: a thin layer that parses arguments and calls one subcommand module.

Each subcommand lives in ``hiball_graph/commands/<name>.py`` and provides
``HELP: str``, ``add_arguments(parser: argparse.ArgumentParser) -> None`` and
``run(args: argparse.Namespace) -> int`` (the exit code). Bad input raises a ``ValueError``
subclass whose message names the file, row and field; it is printed and the exit code is 2. A
subcommand module that fails to import is an error (``ImportError`` naming it), never a
subcommand silently missing from ``--help``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS: dict[str, str] = {
    "simulate": "simulate",
    "calibrate": "calibrate",
    "validate": "validate",
    "compare": "compare",
    "track": "track",
    "intrinsics": "intrinsics",
    "check": "check_dataset",
    "plan": "plan",
}


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, object]]:
    parser = argparse.ArgumentParser(
        prog="hiball",
        description=(
            "hiball-graph: calibrate and track a HiBall-style optical tracker with GTSAM. "
            "SI units in files (m, rad, s); mm and degrees in printed summaries."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    modules: dict[str, object] = {}
    for name, module_name in SUBCOMMANDS.items():
        try:
            module = importlib.import_module(f"hiball_graph.commands.{module_name}")
        except ImportError as exc:  # a broken install: say so, never drop the subcommand
            raise ImportError(
                f"hiball: subcommand {name!r} is unavailable: hiball_graph.commands."
                f"{module_name} failed to import ({exc})"
            ) from exc
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        modules[name] = module
    return parser, modules


def main(argv: list[str] | None = None) -> int:
    parser, modules = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(modules[args.command].run(args) or 0)
    except KeyboardInterrupt:
        print("hiball: interrupted; no partial output was left behind", file=sys.stderr)
        return 130
    except (ValueError, OSError) as exc:
        print(f"hiball {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
