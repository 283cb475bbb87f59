"""The ``hiball`` command: a thin layer that parses arguments and calls one subcommand module.

Each subcommand lives in ``hiball_graph/commands/<name>.py`` and provides
``HELP: str``, ``add_arguments(parser: argparse.ArgumentParser) -> None`` and
``run(args: argparse.Namespace) -> int`` (the exit code); a module whose parser has
subcommands of its own sets ``NESTED = True`` and adds the common options to each of them.

Exit codes and messages (one line on stderr, ``hiball COMMAND: ...``):

- 0 done; 1 the estimate is not usable or the solver failed (the reason is printed);
- 2 refused: bad input (a ``ValueError`` naming the file, line and field), an implausible input,
  or an output directory that cannot be used; argparse's usage errors also exit 2;
- 130 interrupted by Ctrl-C, 143 by SIGTERM: outputs are moved into place only when complete,
  so nothing partial is left behind.

No input ever ends in a traceback: an unexpected exception prints a one-line internal error
(``-v`` adds the traceback).

A subcommand module that fails to import is an error (``ImportError`` naming it), never a
subcommand silently missing from ``--help``.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
import warnings

from hiball_graph.commands.common import HelpFormatter, common_options

SUBCOMMANDS: dict[str, str] = {
    "simulate": "simulate",
    "calibrate": "calibrate",
    "validate": "validate",
    "compare": "compare",
    "track": "track",
    "intrinsics": "intrinsics",
    "check": "check_dataset",
    "plan": "plan",
    "capture": "capture",
    "record": "record",
}

_INPUT_ATTRIBUTES = ("dataset", "a", "b", "ceiling", "head", "dirs")


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C so that every cleanup runs."""


def _on_sigterm(signum, frame):  # pragma: no cover - exercised through a subprocess
    raise Terminated()


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, object]]:
    from hiball_graph import __version__

    parser = argparse.ArgumentParser(
        prog="hiball",
        description=(
            "hiball-graph: calibrate and track a HiBall-style optical tracker with GTSAM. "
            "SI units in files (m, rad, s); mm and degrees in printed summaries. Every -o names "
            "a directory; results go to stdout, progress and warnings to stderr."
        ),
        formatter_class=HelpFormatter,
    )
    parser.add_argument(
        "--version", action="version", version=f"hiball-graph {__version__}", help="print version"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    modules: dict[str, object] = {}
    common = common_options()
    for name, module_name in SUBCOMMANDS.items():
        try:
            module = importlib.import_module(f"hiball_graph.commands.{module_name}")
        except ImportError as exc:  # a broken install: say so, never drop the subcommand
            raise ImportError(
                f"hiball: subcommand {name!r} is unavailable: hiball_graph.commands."
                f"{module_name} failed to import ({exc})"
            ) from exc
        nested = getattr(module, "NESTED", False)
        p = sub.add_parser(
            name,
            help=module.HELP,
            description=module.HELP,
            formatter_class=HelpFormatter,
            parents=[] if nested else [common],
        )
        module.add_arguments(p)
        modules[name] = module
    return parser, modules


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def _inputs(args: argparse.Namespace) -> str:
    names = []
    for attr in _INPUT_ATTRIBUTES:
        v = getattr(args, attr, None)
        if isinstance(v, list):
            names += [str(x) for x in v]
        elif v:
            names.append(str(v))
    return ", ".join(names) or "the input"


def main(argv: list[str] | None = None) -> int:
    parser, modules = build_parser()
    args = parser.parse_args(argv)
    name = args.command + (f" {args.kind}" if getattr(args, "kind", None) else "")
    in_main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGTERM, _on_sigterm) if in_main else None
    try:
        with warnings.catch_warnings():
            if not getattr(args, "verbose", False):  # numpy's overflow notes are not messages
                warnings.simplefilter("ignore", RuntimeWarning)
            return int(modules[args.command].run(args) or 0)
    except Terminated:
        print(f"hiball {name}: terminated; nothing partial was left behind", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"hiball {name}: interrupted; nothing partial was left behind", file=sys.stderr)
        return 130
    except MemoryError:
        print(f"hiball {name}: out of memory on {_inputs(args)}", file=sys.stderr)
        return 1
    except (RuntimeError, ArithmeticError) as exc:  # gtsam's failures, overflow, ...
        print(f"hiball {name}: solver failed on {_inputs(args)}: {_one_line(exc)}", file=sys.stderr)
        return 1
    except (ValueError, OSError) as exc:
        import numpy as np

        if isinstance(exc, np.linalg.LinAlgError):
            print(
                f"hiball {name}: solver failed on {_inputs(args)}: {_one_line(exc)}",
                file=sys.stderr,
            )
            return 1
        print(f"hiball {name}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except Exception as exc:
        if getattr(args, "verbose", False):
            import traceback

            traceback.print_exc()
        print(
            f"hiball {name}: internal error on {_inputs(args)} ({type(exc).__name__}: "
            f"{_one_line(exc)}); rerun with -v for the traceback",
            file=sys.stderr,
        )
        return 1
    finally:
        if in_main and old is not None:
            signal.signal(signal.SIGTERM, old)


if __name__ == "__main__":
    sys.exit(main())
