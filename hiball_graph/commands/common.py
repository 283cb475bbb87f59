"""What the commands share: the output options, progress on stderr, warnings.

Progress goes to stderr (``-q`` silences it, ``-v`` adds detail); results to stdout. Progress
bars (tqdm) are drawn only when stderr is a terminal and ``-q`` is not given.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Iterable

from hiball_graph.plausibility import Finding


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows each option's default, except where it is None or a flag's False (the help text
    says what happens then)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (
            "%(default)" in text
            or not action.option_strings
            or any(action.default is x for x in (None, False, argparse.SUPPRESS))
        ):
            return text
        return text + " (default: %(default)s)"


def common_options() -> argparse.ArgumentParser:
    """The options every command has: -q/--quiet and -v/--verbose (a parent parser)."""
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "-q", "--quiet", action="store_true", help="no progress on stderr (warnings still shown)"
    )
    g.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        help="more progress detail; the traceback of an internal error",
    )
    return p


def add_output_arguments(p: argparse.ArgumentParser, what: str, *, required: bool = True) -> None:
    """``-o/--out DIR`` (a directory, always) and ``--overwrite``."""
    p.add_argument(
        "-o",
        "--out",
        required=required,
        metavar="DIR",
        help=f"output directory: {what}"
        + ("" if required else " (default: write nothing, print only)"),
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace DIR if it holds an earlier output of this same command (never anything else)",
    )


def show_bars(args: argparse.Namespace) -> bool:
    """Draw progress bars: stderr is a terminal and not ``-q``."""
    return not getattr(args, "quiet", False) and sys.stderr.isatty()


def progress_printer(args: argparse.Namespace, detail: bool = False) -> Callable[[str], None]:
    """A ``say(msg)`` printing ``[  12.3 s] msg`` on stderr (silent with ``-q``; messages with
    ``detail=True`` only with ``-v``)."""
    start = time.perf_counter()
    quiet = getattr(args, "quiet", False) or (detail and not getattr(args, "verbose", False))

    def say(msg: str) -> None:
        if not quiet:
            print(f"[{time.perf_counter() - start:6.1f} s] {msg}", file=sys.stderr, flush=True)

    return say


def print_warnings(command: str, findings: Iterable[Finding]) -> list[dict]:
    """Print each plausibility warning on stderr (always: ``-q`` does not hide them); returns
    them as dicts for the report."""
    out = []
    for f in findings:
        print(f"hiball {command}: warning: {f}", file=sys.stderr)
        out.append(f.to_dict())
    return out


def add_motion_arguments(p: argparse.ArgumentParser) -> None:
    """The trackers' motion model (white-noise accelerations) and iSAM2's state spacing."""
    p.add_argument("--q-v", type=float, default=0.03, help="white acceleration, (m/s)^2/s")
    p.add_argument(
        "--q-omega", type=float, default=0.05, help="white angular acceleration, (rad/s)^2/s"
    )
    p.add_argument(
        "--sightings-per-state",
        type=int,
        default=0,
        help="iSAM2: sightings per pose state (default 0: the motion model's, cv 4, ca 8)",
    )
    p.add_argument("--lag", type=float, default=0.05, help="iSAM2 smoother lag, s")
    p.add_argument(
        "--motion-model",
        choices=("cv", "ca"),
        default="cv",
        help="iSAM2 motion model: cv constant velocity (white acceleration, --q-v, --q-omega); "
        "ca constant acceleration (white jerk, its own densities; docs/tracking.md)",
    )


def add_rig_head_argument(p: argparse.ArgumentParser) -> None:
    """``--head FILE`` of the commands that read a controller."""
    p.add_argument(
        "--head",
        metavar="FILE",
        help="head model JSON (required with a real controller; default with a simulated rig: "
        "the rig's head)",
    )


def add_live_arguments(p: argparse.ArgumentParser) -> None:
    """``--spawn`` / ``--connect [URL]``: stream the rerun recording to a viewer as the work
    proceeds (the .rrd file is still written unless ``--no-rrd``)."""
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--spawn",
        action="store_true",
        help="start a rerun viewer and stream the recording to it while the work proceeds",
    )
    g.add_argument(
        "--connect",
        nargs="?",
        const="rerun+http://127.0.0.1:9876/proxy",
        metavar="URL",
        help="stream the recording to a running rerun viewer or server while the work "
        "proceeds (URL default: rerun+http://127.0.0.1:9876/proxy)",
    )


def live_viewer(args: argparse.Namespace):
    """The ``LiveViewer`` asked for by ``--spawn`` / ``--connect``, or None; a ``--connect``
    URL nobody listens at is refused before any work (ValueError)."""
    from hiball_graph.viz.recording import LiveViewer, check_live

    if getattr(args, "spawn", False):
        return LiveViewer("spawn")
    url = getattr(args, "connect", None)
    if url is None:
        return None
    live = LiveViewer("connect", url)
    check_live(live)
    return live


def layout_and_scene(args: argparse.Namespace, default_rows: int = 35, default_strips: int = 10):
    """(layout, scene or None) from ``args.scene`` (a simulation output, read with
    ``simulate.scene.load_scene``), ``args.rows`` and ``args.strips`` (None: the scene's, or the
    defaults): with a scene, its layout, refused if --rows/--strips ask for another."""
    from hiball_graph.ceiling import CeilingLayout

    rows, strips = getattr(args, "rows", None), getattr(args, "strips", None)
    if getattr(args, "scene", None) is None:
        rows = default_rows if rows is None else rows
        strips = default_strips if strips is None else strips
        return CeilingLayout(n_rows=rows, strips_per_row=strips), None
    from hiball_graph.simulate.scene import load_scene

    scene = load_scene(args.scene)
    if rows is not None or strips is not None:
        rows = scene.layout.n_rows if rows is None else rows
        strips = scene.layout.strips_per_row if strips is None else strips
        scene.check_layout(CeilingLayout(n_rows=rows, strips_per_row=strips))
    return scene.layout, scene
