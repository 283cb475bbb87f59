"""The calibration review: the worst items are the injected outliers; the recording read back
with rerun's own reader (entities, components, row counts, the worst sighting's ids); the PLY
read by open3d's tensor API and by a plain reader; the robust colour scale; live streaming to a
headless rerun server."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from test_calibration_scene import make_scene

from hiball_graph.calibration.review import review
from hiball_graph.calibration.solve import calibrate
from hiball_graph.cli import main
from hiball_graph.viz import calibration as vc
from hiball_graph.viz.scales import WHITENED_MAX, robust_limits, sigma_rgb, whitened_rgb

N_OUT = 4


@pytest.fixture(scope="module")
def solved():
    """A small scene with 4 injected 40-sigma outliers (known sighting ids), calibrated."""
    scene = make_scene(seed=5, outliers=N_OUT)
    result = calibrate(scene.data)
    return scene, result, review(scene.data, result)


def _chunks(path: Path) -> dict[str, list]:
    import rerun as rr

    out: dict[str, list] = {}
    with warnings.catch_warnings():  # a file saved by a server has no footer: stream() reads it
        warnings.simplefilter("ignore")
        reader = rr.chunk.RrdReader(str(path))
    for c in reader.stream():
        out.setdefault(c.entity_path, []).append(c)
    return out


def _column(chunks, name: str) -> list:
    """All values of a component over the chunks (one list per row, flattened)."""
    vals = []
    for c in chunks:
        rb = c.to_record_batch()
        if name in rb.schema.names:
            for row in rb.column(name).to_pylist():
                vals.extend(row if isinstance(row, list) else [row])
    return vals


def test_injected_outliers_are_the_worst_sightings(solved):
    scene, result, rv = solved
    d = scene.data
    worst = d.sighting_ids[rv.worst_sightings(N_OUT)]
    assert set(worst.tolist()) == set(scene.outlier_ids.tolist())
    assert np.all(rv.norm[rv.worst_sightings(N_OUT)] > 20)  # 40 sigma injected on each axis
    # rejected ones carry their reason, used ones none
    assert all(rv.reason[k] for k in np.flatnonzero(~rv.used))
    assert not any(rv.reason[k] for k in np.flatnonzero(rv.used))
    # the outliers' LEDs lead the LED ranking
    out_leds = {int(d.led_id[np.flatnonzero(d.sighting_ids == s)[0]]) for s in scene.outlier_ids}
    assert out_leds <= set(rv.worst_leds(len(out_leds)).tolist())
    # per-view and per-pose counts add up to the sightings
    assert rv.view_n.sum() + rv.view_rejected.sum() == d.n_sightings
    assert rv.pose_n.sum() == result.summary.n_used
    # the used sightings' RMS per view is the whitened RMS (consistent noise ~ 1)
    assert 0.7 < np.nanmedian(rv.view_rms) < 1.3


def test_recording_read_back(solved, tmp_path):
    import rerun as rr

    scene, result, rv = solved
    d = scene.data
    path = vc.write_rrd(tmp_path / "calibration.rrd", d, result, rv)
    reader = rr.chunk.RrdReader(str(path))
    assert len(reader.blueprints()) == 1  # the layout travels with the recording
    ch = _chunks(path)
    assert not [e for e in ch if "pose_0" in e]  # no per-pose empty entities
    for e in (
        "/world/leds/calibrated",
        "/world/leds/sigma_ellipsoids",
        "/world/poses/solved",
        "/world/head",
        "/world/rejected",
        "/bars/view_rms_whitened",
        "/bars/pose_rms_whitened",
        "/review/summary",
        "/review/worst_sightings",
        "/review/worst_leds",
    ):
        assert e in ch, e
    # every used sighting once, by view entity; the rejected apart
    views = [e for e in ch if e.startswith("/world/residuals/view_")]
    ids = np.concatenate([np.array(_column(ch[e], "Sighting:sighting_id")) for e in views])
    assert len(ids) == result.summary.n_used == len(np.unique(ids))
    for e in views:
        v = int(e.rsplit("_", 1)[1])
        assert set(_column(ch[e], "Sighting:view")) == {v}
        assert set(_column(ch[e], "Arrows3D:class_ids")) == {v}
    rej_ids = _column(ch["/world/rejected"], "Sighting:sighting_id")
    assert sorted(rej_ids) == sorted(r.sighting_id for r in result.removed)
    assert all("sigma" in r for r in _column(ch["/world/rejected"], "Sighting:reason"))
    # the worst sighting's ids, queried from the table, match the data and the 3-D entity
    top = ch["/review/worst_sightings"][0].to_record_batch()
    assert top.column("rank").to_pylist()[0] == 1
    sid = top.column("WorstSighting:sighting_id").to_pylist()[0][0]
    assert sid in scene.outlier_ids
    k = int(np.flatnonzero(d.sighting_ids == sid)[0])
    assert top.column("WorstSighting:led_id").to_pylist()[0][0] == d.led_id[k]
    assert top.column("WorstSighting:pose_id").to_pylist()[0][0] == d.pose_ids[d.pose_index[k]]
    assert top.column("WorstSighting:view").to_pylist()[0][0] == d.view[k]
    i = rej_ids.index(sid)
    assert _column(ch["/world/rejected"], "Sighting:led_id")[i] == d.led_id[k]
    # colours: the fixed whitened scale
    views_col = _column(ch[views[0]], "Arrows3D:colors")
    norms = np.array(_column(ch[views[0]], "Sighting:whitened_norm"))
    rgba = whitened_rgb(norms).astype(np.uint32)
    packed = (rgba[:, 0] << 24) | (rgba[:, 1] << 16) | (rgba[:, 2] << 8) | 255
    np.testing.assert_array_equal(np.array(views_col, dtype=np.uint32), packed)
    # counts
    n_cost = sum(
        len(_column(ch[e], "Scalars:scalars"))
        for e in ch
        if e.startswith("/plots/cost/pass_") and e != "/plots/cost/pass_start"
    )
    assert n_cost == len(result.history)
    assert len(_column(ch["/plots/cost/pass_start"], "Scalars:scalars")) == 2  # two passes
    assert len(_column(ch["/world/leds/sigma_ellipsoids"], "Ellipsoids3D:centers")) == int(
        result.led_seen.sum()
    )
    assert sum(c.num_rows for c in ch["/world/head"]) == d.n_poses
    assert len(_column(ch["/bars/view_rms_whitened"], "BarChart:values")) == 1
    text = _column(ch["/review/summary"], "TextDocument:text")[0]
    assert f"0..{WHITENED_MAX:g} sigma" in text and f"| 1 | {sid} |" in text


def _read_ply(path: Path) -> tuple[list[str], np.ndarray]:
    """A plain binary PLY reader: header lines and the vertex records."""
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode("ascii").splitlines()
    types = {"double": "<f8", "float": "<f4", "uchar": "u1", "int": "<i4"}
    fields = [(ln.split()[2], types[ln.split()[1]]) for ln in header if ln.startswith("property")]
    n = int(next(ln for ln in header if ln.startswith("element vertex")).split()[2])
    assert "format binary_little_endian 1.0" in header
    return header, np.frombuffer(raw[end:], dtype=fields, count=n)


def test_ply_has_ids_and_sigmas_on_a_robust_scale(solved, tmp_path):
    import open3d as o3d

    _, result, _ = solved
    sigma = result.led_sigma.copy()
    sigma[7, 2] *= 1000  # one badly determined LED must not wash out the others
    path = vc.write_ply(
        tmp_path / "c.ply", result.leds, sigma, result.led_seen, result.led_sigma_shape
    )
    header, v = _read_ply(path)
    np.testing.assert_array_equal(v["led_id"], np.arange(len(result.leds)))
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], 1), result.leds)
    np.testing.assert_allclose(v["sigma_z"], sigma[:, 2], rtol=1e-6)
    lim = robust_limits(1e3 * sigma[result.led_seen, 2])
    assert any(f"{lim[1]:.4g} mm" in ln for ln in header if ln.startswith("comment"))
    colours = np.stack([v["red"], v["green"], v["blue"]], 1)
    np.testing.assert_array_equal(colours, sigma_rgb(1e3 * sigma[:, 2], lim))
    _, counts = np.unique(colours, axis=0, return_counts=True)
    # spread, not one colour (measured: 32 colours, the largest 10 % of the LEDs: the world-frame
    # sigmas of the nominal frame are more uniform than the thesis frame's, which grew from LED 0)
    assert len(counts) >= 30 and counts.max() < 0.15 * len(colours)

    pc = o3d.t.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(pc.point.led_id.numpy().ravel(), v["led_id"])
    np.testing.assert_allclose(pc.point.sigma_z.numpy().ravel(), sigma[:, 2], rtol=1e-6)
    np.testing.assert_allclose(pc.point.positions.numpy(), result.leds, atol=0)


def test_plots_are_written(solved, tmp_path):
    scene, result, rv = solved
    d = scene.data
    vc.plot_residual_review(
        rv, result.leds, d.pose_index, d.led_id, d.sighting_ids, tmp_path / "r.png"
    )
    vc.plot_cost([(r.solve_pass, r.iteration, r.error) for r in result.history], tmp_path / "c.png")
    vc.plot_per_pose_rms(rv, d.bar_position, tmp_path / "p.png")
    for name in ("r", "c", "p"):
        assert (tmp_path / f"{name}.png").stat().st_size > 10_000


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    out = tmp_path_factory.mktemp("live") / "camp"
    argv = ["simulate", "campaign", "-o", str(out), "--rows", "12", "--strips", "4"]
    assert main([*argv, "--positions", "14", "--readings", "20", "--seed", "3", "-q"]) == 0
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_connect_streams_to_a_running_server_and_still_writes_the_file(campaign, tmp_path):
    """A headless ``rerun --serve`` that saves what it receives stands in for a viewer."""
    port = _free_port()
    received = tmp_path / "received.rrd"
    import rerun_cli

    # the viewer binary itself (the `rerun` script in front of it would not pass Ctrl-C on),
    # with Ctrl-C at its default even when this run was started in the background (where a
    # shell ignores SIGINT for its children)
    rerun_exe = Path(rerun_cli.__file__).parent / "rerun"
    server = subprocess.Popen(
        [str(rerun_exe), "--port", str(port), "--save", str(received)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                time.sleep(0.1)
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        out = tmp_path / "cal"
        argv = ["calibrate", str(campaign), "-o", str(out), "--covariance", "none", "--no-plots"]
        assert main([*argv, "--connect", url, "-q"]) == 0
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(timeout=120)  # it saves what it received first; slow on a starved machine
    live, saved = _chunks(received), _chunks(out / "calibration.rrd")
    assert "/review/worst_sightings" in live and "/world/leds/calibrated" in live
    assert set(saved) == set(live)
    report = json.loads((out / "report.json").read_text())
    first = report["review"]["worst_sightings"][0]["sighting_id"]
    top = saved["/review/worst_sightings"][0].to_record_batch()
    assert top.column("WorstSighting:sighting_id").to_pylist()[0][0] == first


def test_connect_to_nothing_is_refused_before_any_work(campaign, tmp_path, capsys):
    url = f"rerun+http://127.0.0.1:{_free_port()}/proxy"
    out = tmp_path / "cal"
    assert main(["calibrate", str(campaign), "-o", str(out), "--connect", url, "-q"]) == 2
    err = capsys.readouterr().err
    assert "--connect" in err and "no rerun viewer" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    assert main(["calibrate", str(campaign), "-o", str(out), "--connect", "http://x/y"]) == 2
    with pytest.raises(SystemExit):
        main(["calibrate", str(campaign), "-o", str(out), "--spawn", "--connect"])


def test_spawn_asks_for_a_spawned_viewer():
    from hiball_graph.cli import build_parser
    from hiball_graph.commands.common import live_viewer

    parser, _ = build_parser()
    args = parser.parse_args(["calibrate", "d", "-o", "x", "--spawn"])
    live = live_viewer(args)
    assert live.mode == "spawn" and live.address == ("127.0.0.1", 9876)
    args = parser.parse_args(["track", "d", "--ceiling", "c", "-o", "x", "--connect"])
    assert args.connect == "rerun+http://127.0.0.1:9876/proxy"
