"""The intrinsics recording read back with rerun's reader: the head drawn in place, one
residual-field view per LED distance, units stated."""

from __future__ import annotations

import numpy as np

from hiball_graph.head import N_VIEWS, SENSOR_DISTANCE_M, nominal_head
from hiball_graph.viz.intrinsics import UNIT_TEXT, write_rerun


def test_intrinsics_recording(tmp_path):
    import rerun as rr

    rng = np.random.default_rng(4)
    n = 6000
    views = rng.integers(0, N_VIEWS, n)
    uv = rng.uniform(-0.8, 0.8, (n, 2))
    distance = rng.choice([0.6, 1.4], n)
    residual = 1e-4 * rng.standard_normal((n, 2)) + 3e-4 * (distance[:, None] == 0.6)
    leds = rng.normal(size=(n, 3))
    per_view = {
        "revised+axis": np.sqrt(np.bincount(views, np.sum(residual**2, 1) / 2) / np.bincount(views))
    }
    path = write_rerun(
        nominal_head(),
        leds,
        residual,
        per_view,
        tmp_path / "i.rrd",
        views=views,
        uv=uv,
        distance=distance,
    )
    reader = rr.chunk.RrdReader(str(path))
    assert len(reader.blueprints()) == 1
    ch = {}
    for c in reader.stream():
        ch.setdefault(c.entity_path, []).append(c.to_record_batch())
    for d in ("d_0600mm", "d_1400mm"):
        fields = [e for e in ch if e.startswith(f"/fields/{d}/view_")]
        assert len(fields) == N_VIEWS
    # the 0.6 m field carries the 3e-4 bias: its mean residual shows it, the 1.4 m one does not
    mu6 = np.concatenate(
        [
            b.column("mean_u_1e4").to_pylist()[0]
            for e in ch
            if e.startswith("/fields/d_0600mm/view_")
            for b in ch[e]
        ]
    )
    mu14 = np.concatenate(
        [
            b.column("mean_u_1e4").to_pylist()[0]
            for e in ch
            if e.startswith("/fields/d_1400mm/view_")
            for b in ch[e]
        ]
    )
    assert abs(np.median(mu6) - 3.0) < 0.5 and abs(np.median(mu14)) < 0.5
    # sensors in place: on the faces, not at the origin
    strips = ch["/head/sensors"][0].column("LineStrips3D:strips").to_pylist()[0]
    centres = np.array([np.mean(np.array(s)[:4], axis=0) for s in strips])
    np.testing.assert_allclose(np.linalg.norm(centres, axis=1), SENSOR_DISTANCE_M, rtol=1e-5)
    assert len(np.unique(np.round(centres, 4), axis=0)) == 6
    text = ch["/review/summary"][0].column("TextDocument:text").to_pylist()[0][0]
    assert UNIT_TEXT in text
    bars = ch["/bars/rms_per_view/revised_axis"][0].column("BarChart:values").to_pylist()
    assert bars
