"""``hiball compare A.csv B.csv [-o DIR] [--json] [--partial]``: compare two ceiling maps.

LEDs are matched by id, A is aligned onto B rigidly (Umeyama/Kabsch on the matched points, never
ICP), the best similarity scale is reported as (s - 1) in ppm, and the per-LED differences are
summarized in mm, raw and after the rigid alignment; with sigma columns in both maps, the
fraction of LEDs within 3 combined sigma. ``-o DIR`` writes DIR/compare.json and
DIR/map_differences.png, whole at the end.
"""

from __future__ import annotations

import argparse
import json

from hiball_graph.commands.common import add_output_arguments
from hiball_graph.fileio import json_safe

HELP = "compare two ceiling maps: id matching, rigid + scale alignment, per-LED differences (mm)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("a", metavar="A.csv", help="first ceiling map (aligned onto B)")
    parser.add_argument("b", metavar="B.csv", help="second ceiling map (reference frame)")
    add_output_arguments(parser, "compare.json and map_differences.png", required=False)
    parser.add_argument(
        "--json", action="store_true", help="print the JSON summary to stdout instead of text"
    )
    parser.add_argument(
        "--partial",
        action="store_true",
        help="compare the LEDs present in both maps instead of failing on different id sets",
    )


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from hiball_graph.compare import CHI3_WITHIN_3SIGMA, map_differences
    from hiball_graph.inputs import read_map
    from hiball_graph.output import prepare_output, writing

    inputs = [args.a, args.b]
    target = None
    if args.out:
        target = prepare_output(args.out, "compare", overwrite=args.overwrite, inputs=inputs)
    ids_a, xyz_a, sig_a = read_map(args.a)
    ids_b, xyz_b, sig_b = read_map(args.b)
    d = map_differences(
        ids_a, xyz_a, ids_b, xyz_b, sig_a, sig_b, str(args.a), str(args.b), args.partial
    )
    report = {"a": str(args.a), "b": str(args.b), **d.summary_dict()}
    ax = d.rms_axes * 1e3
    rax = d.raw_rms_axes * 1e3
    worst = int(d.ids[np.argmax(d.aligned_norm)])
    lines = [
        f"compare {args.a} -> {args.b}: {len(d.ids)} LEDs matched by id"
        + (
            f" ({d.n_only_a} only in A, {d.n_only_b} only in B)" if d.n_only_a or d.n_only_b else ""
        ),
        f"  raw (no alignment): RMS {d.raw_rms * 1e3:.4f} mm, max {d.raw_max * 1e3:.4f} mm, "
        f"RMS x/y/z {rax[0]:.4f} / {rax[1]:.4f} / {rax[2]:.4f} mm",
        f"  rigid alignment: rotation {d.rotation_deg:.5f} deg, translation "
        f"{np.linalg.norm(d.t) * 1e3:.4f} mm",
        f"  after rigid alignment: RMS {d.rms * 1e3:.4f} mm, max {d.max * 1e3:.4f} mm (LED "
        f"{worst}), RMS x/y/z {ax[0]:.4f} / {ax[1]:.4f} / {ax[2]:.4f} mm",
        f"  best similarity scale: s - 1 = {d.scale_ppm:.2f} ppm",
    ]
    if d.within_3sigma is not None:
        lines.append(
            f"  within 3 combined sigma: {100 * d.within_3sigma:.1f} % of LEDs "
            f"(expected {100 * CHI3_WITHIN_3SIGMA:.1f} % if the sigmas are right)"
        )
    else:
        lines.append("  sigma check: skipped (both maps need sx, sy, sz columns)")
    if target is not None:
        from hiball_graph.viz.validation import plot_map_differences

        with writing(target, inputs) as out:
            # intersect1d returns the common ids sorted, as d.ids: ib follows d.ids' order.
            _, ib, _ = np.intersect1d(ids_b, d.ids, assume_unique=True, return_indices=True)
            xy = xyz_b[ib][:, :2]
            plot_map_differences(d, xy, out / "map_differences.png")
            per_led = {
                "led_id": d.ids.tolist(),
                "aligned_m": d.aligned.tolist(),
                "raw_m": d.raw.tolist(),
            }
            (out / "compare.json").write_text(
                json.dumps(json_safe({**report, "per_led": per_led}), indent=1, allow_nan=False)
                + "\n"
            )
        lines.append(f"written to {target.path}/: compare.json, map_differences.png")
    if args.json:
        print(json.dumps(json_safe(report), indent=1, allow_nan=False))
    else:
        print("\n".join(lines))
    return 0
