"""Calibration that survives real data, on small synthetic scenes: the gate at the initial
guess, the robust first pass and re-admission, recovery from an indeterminate system by removing
sightings, a non-finite cost, the scale's plausibility and the bar's own length errors, the
world frame's definition applied to the truth, the map's error draws against the analytic
covariances, and the grade's evidence. (Thesis-scale worlds: tools/bench_calibration_robust.py
and the slow tests at the bottom.)"""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
from test_calibration_scene import make_scene

from hiball_graph import keys
from hiball_graph.bar import bar_metric
from hiball_graph.calibration.evaluation import compare_to_truth, rigid_fit
from hiball_graph.calibration.gate import MIN_DEPTH_M, initial_gate
from hiball_graph.calibration.optimize import CalibrationFailed, Indeterminate
from hiball_graph.calibration.prediction import PosePrediction, map_error_draws
from hiball_graph.calibration.report import grade
from hiball_graph.calibration.scale import SCALE_LIMIT, ScaleDecision, _station_lengths
from hiball_graph.calibration.solve import (
    CalibrationOptions,
    SolveState,
    _recover,
    bundle_adjust,
    calibrate,
    express_in_world_frame,
    led_covariances,
    usability,
)
from hiball_graph.geometry import rot_z

CONVERGED = "converged (relative or absolute cost decrease below tolerance)"


def _with_reflections(data, fraction: float, seed: int):
    """``data`` plus extra sightings: copies of ``fraction`` of its sightings (the same pose,
    view and LED) at a uniform random (u, v) in the usable square; returns (data, is_reflection)."""
    rng = np.random.default_rng(seed)
    k = rng.choice(data.n_sightings, size=max(1, round(fraction * data.n_sightings)), replace=False)
    extra = {
        "pose_index": data.pose_index[k],
        "led_id": data.led_id[k],
        "view": data.view[k],
        "uv": rng.uniform(-0.8, 0.8, (len(k), 2)),
        "sigma": data.sigma[k],
        "sighting_ids": data.sighting_ids.max() + 1 + np.arange(len(k)),
    }
    out = dataclasses.replace(
        data, **{name: np.concatenate([getattr(data, name), v]) for name, v in extra.items()}
    )
    return out, np.r_[np.zeros(data.n_sightings, dtype=bool), np.ones(len(k), dtype=bool)]


@pytest.fixture(scope="module")
def clean():
    scene = make_scene(seed=21)
    return scene, calibrate(scene.data, CalibrationOptions(predict_poses=0))


def test_gate_separates_reflections_from_inliers_at_the_initial_guess(clean):
    """After the robust pose re-fit every inlier is within 5 installation sigmas of its
    prediction (the LED prior: 12.7 mm / 3), while a reflection at a random place in the
    usable square lands within it only by chance (~(10 σ_L f / d)² / 1.6² of the square)."""
    scene, _ = clean
    data, refl = _with_reflections(scene.data, 0.02, seed=1)
    g = initial_gate(data, CalibrationOptions().led_prior_sigma_m, 5.0)
    assert not g.bad[~refl].any(), np.max(g.distance[~refl])
    assert g.bad[refl].mean() > 0.9
    assert np.all(g.depth[~refl] > MIN_DEPTH_M)


def test_reflections_are_removed_and_the_map_is_the_clean_one(clean):
    """2 % reflections, default options: every one is out, at most 0.1 % of the inliers, and the
    map is the clean run's to a small fraction of its shape sigma."""
    scene, ref = clean
    data, refl = _with_reflections(scene.data, 0.02, seed=2)
    r = calibrate(data, CalibrationOptions(predict_poses=0))
    assert r.summary.usable, r.summary.reasons
    assert not r.used[refl].any()
    assert np.count_nonzero(~r.used[~refl]) <= max(1, 0.001 * scene.data.n_sightings) + (
        ref.summary.n_removed
    )
    seen = ref.led_seen
    z = np.abs(r.leds[seen] - ref.leds[seen]) / ref.led_sigma_shape[seen]
    assert np.max(z) < 0.3, np.max(z)


def test_one_gross_outlier_does_not_sink_good_sightings(clean):
    """Issue 8: one sighting 2000 sigma off used to drag its neighbours past the rejection
    threshold (hundreds removed); the robust first pass keeps it alone."""
    scene, ref = clean
    data = scene.data
    uv = data.uv.copy()
    uv[100] += 2000 * data.sigma[100]
    r = calibrate(dataclasses.replace(data, uv=uv), CalibrationOptions(predict_poses=0))
    assert not r.used[100]
    assert r.summary.n_removed <= ref.summary.n_removed + 1
    assert r.summary.usable


def test_a_strip_installed_beyond_the_tolerance_is_readmitted_and_calibrated():
    """One strip installed 100 mm off its nominal place (far beyond the ½ in tolerance): the
    gate holds most of its sightings out of the first solve (the others where the robust pose
    re-fit absorbs part of the offset); its LEDs, placed where the solved poses see them, fit
    again, come back pass after pass (measured: 72 of the 81 held out, 91 % of the strip's
    sightings used after the 5 passes), and are calibrated like the others."""
    strip = 12
    scene = make_scene(seed=26, strip_offset=(strip, (0.0, 0.1, 0.0)))
    d = scene.data
    on_strip = d.layout.strip_of(d.led_id) == strip
    g = initial_gate(d, CalibrationOptions().led_prior_sigma_m, 5.0)
    assert on_strip.sum() > 100 and g.bad[on_strip].mean() > 0.5
    r = calibrate(d, CalibrationOptions(predict_poses=0))
    assert r.summary.usable, r.summary.reasons
    assert r.summary.n_readmitted >= 0.8 * np.count_nonzero(g.bad & on_strip)
    assert r.used[on_strip].mean() > 0.85
    leds = np.unique(d.led_id[on_strip])
    cmp = compare_to_truth(r, d, {"leds": scene.true_leds})
    assert cmp["leds_shape"]["rms_mm"] < 0.5  # the strip is not left at its nominal place
    R, t = rigid_fit(r.leds[r.led_seen], scene.true_leds[r.led_seen])
    err = np.linalg.norm(r.leds[leds] @ R.T + t - scene.true_leds[leds], axis=1)
    assert np.max(err / np.max(r.led_sigma_shape[leds], axis=1)) < 5


def test_recovery_removes_the_sightings_at_a_camera_plane():
    """An indeterminate LED whose estimate sits at a view's camera plane: its sightings there
    leave (never re-admitted), the LED is flagged, reset to nominal, and the pass can restart."""
    scene = make_scene(seed=22)
    d = scene.data
    j = int(np.bincount(d.led_id).argmax())
    rows = np.flatnonzero(d.led_id == j)
    n0 = rows[0]
    i = int(d.pose_index[n0])
    R, t = d.initial_R.copy(), d.initial_t.copy()
    leds = d.nominal_leds.copy()
    # the LED 5 cm in front of pose i's head: within MIN_DEPTH_M of that view's camera
    leds[j] = t[i] + R[i] @ np.array([0.0, 0.0, 0.05])
    values = gtsam.Values()
    for k in range(d.n_poses):
        values.insert(keys.X(k), gtsam.Pose3(gtsam.Rot3(R[k]), gtsam.Point3(*t[k])))
    values.insert(keys.L(j), leds[j])
    used = np.ones(d.n_sightings, dtype=bool)
    state = SolveState(R, t, leds, {}, used, ~used, np.full(d.n_sightings, "", object), {})
    exc = Indeterminate(keys.L(j), values, ())
    what = _recover(d, state, exc, np.array([j]))
    out = rows[~state.used[rows]]
    assert len(out) >= 1 and "camera plane" in what
    assert np.all(state.excluded[out]) and np.all(state.reasons[out] != "")
    assert j in state.flags and np.allclose(state.leds[j], d.nominal_leds[j])
    with pytest.raises(CalibrationFailed, match="no sighting to remove"):
        _recover(d, state, Indeterminate(keys.T(0, 1), values, ()), np.array([j]))


def test_an_indeterminate_led_is_recovered_without_a_traceback():
    """An LED seen from a single pose with a prior of 1 km: its depth is held by nothing, the
    solver says indeterminate; its sightings are removed (flagged), the rest calibrates."""
    scene = make_scene(seed=23)
    d = scene.data
    pairs = np.unique(np.stack([d.led_id, d.pose_index], 1), axis=0)
    single = np.flatnonzero(np.bincount(pairs[:, 0], minlength=d.n_leds) == 1)
    assert len(single)
    opts = CalibrationOptions(led_prior_sigma_m=1e3, predict_poses=0, covariance="none")
    r = calibrate(d, opts)
    assert r.summary.n_recovered > 0
    flagged = [j for j, why in r.led_flags.items() if why.startswith("indeterminate")]
    assert flagged and set(flagged) <= set(single.tolist())
    assert not r.used[np.isin(d.led_id, flagged)].any()


def test_a_non_finite_cost_stops_with_a_reason():
    scene = make_scene(seed=24)
    sigma = scene.data.sigma.copy()
    sigma[5] = 1e-300  # a valid number whose whitened residual squared overflows
    with pytest.raises(CalibrationFailed, match="non-finite cost"):
        calibrate(dataclasses.replace(scene.data, sigma=sigma), CalibrationOptions(robust="none"))


def test_usable_needs_a_plausible_scale_and_two_bar_positions():
    fine = ScaleDecision(1.00001, True, "applied", 1e-5, {}, None)
    ok, _ = usability(CONVERGED, 1.0, 0, 1000, True, scale=fine, bar_positions=2)
    assert ok
    bad = dataclasses.replace(fine, eta=1.5, applied=False, reason="not applied: scale 1.5")
    ok, why = usability(CONVERGED, 1.0, 0, 1000, True, scale=bad, bar_positions=9)
    assert not ok and any("scale 1.5" in x for x in why)
    ok, why = usability(CONVERGED, 1.0, 0, 1000, True, scale=fine, bar_positions=1)
    assert not ok and any("1 bar position" in x for x in why)


def test_bar_lengths_off_by_two_percent_are_not_applied_and_not_usable(clean):
    scene, _ = clean
    d = scene.data
    lengths = {k: 1.02 * v for k, v in d.bar_lengths.items()}
    r = calibrate(dataclasses.replace(d, bar_lengths=lengths), CalibrationOptions(predict_poses=0))
    assert abs(r.summary.bar_scale - 1) > SCALE_LIMIT
    assert not r.summary.bar_scale_applied and r.scale == 1.0
    assert not r.summary.usable and grade(r)[0] == "D"


def test_station_length_errors_are_seen_and_enter_the_scale_sigma():
    """A bar whose stations are 30 µm off their nominal places (the same at every placement):
    the errors' means per station pair show it; the estimated station sigma is of that size,
    and eta's variance gets the bias it causes; a perfect bar gets ~nothing."""
    rng = np.random.default_rng(5)
    R, t, bp, st, ori = [], [], [], [], []
    for b in range(30):
        yaw = rng.uniform(0, np.pi)
        c = rng.uniform(0, 3, 3)
        for o in (0, 90, 180, 270):
            for s in range(4):
                R.append(rot_z(np.radians(o)))
                t.append(c + rot_z(yaw) @ np.array([0.25 * s, 0, 0]))
                bp.append(b)
                st.append(s)
                ori.append(o)
    R, t = np.array(R), np.array(t)
    lengths = {(a, b): 0.25 * (b - a) for a in range(4) for b in range(a + 1, 4)}
    delta = np.array([30e-6, -30e-6, 10e-6, -20e-6])
    for label, dst in (("perfect", np.zeros(4)), ("off", delta)):
        t_bar = t.copy()  # station s's head moved along the bar by the station's error
        for k, s in enumerate(st):
            i0 = k - s
            axis = (t[i0 + 1] - t[i0]) / 0.25
            t_bar[k] = t[k] + dst[s] * axis
        t_bar += rng.normal(scale=2e-6, size=t.shape)
        m = bar_metric(R, t_bar, np.array(bp), np.array(st), np.array(ori), lengths)
        e = m.scale_factor() * m.estimated_m - m.known_m
        _, var_st, var_eta = _station_lengths(m, e)
        if label == "perfect":
            assert np.sqrt(var_st) < 3e-6 and np.sqrt(var_eta) < 1e-5
        else:
            assert 10e-6 < np.sqrt(var_st) < 60e-6
            assert np.sqrt(var_eta) > 2e-5


def test_truth_is_expressed_in_the_calibrations_frame_definition(clean):
    """Apples to apples: a truth given in another frame (rotated and shifted) compares the same,
    because the comparison applies the calibration's frame rule to the true map itself."""
    scene, r = clean
    a = compare_to_truth(r, scene.data, {"leds": scene.true_leds})
    A = rot_z(0.3)
    moved = scene.true_leds @ A.T + np.array([1.0, -2.0, 0.5])
    b = compare_to_truth(r, scene.data, {"leds": moved})
    for k in ("rms_mm", "max_mm", "fraction_inside_3sigma_all_axes"):
        assert a["leds_ceiling_frame"][k] == pytest.approx(b["leds_ceiling_frame"][k], rel=1e-9)


@pytest.mark.parametrize("frame", ["nominal", "thesis"])
def test_map_error_draws_match_the_analytic_covariances(frame):
    """The draws behind the predicted pose error (solver's information, frame rule, scale) have
    the analytic world-frame covariances: per LED and axis the sample variance of 800 draws is
    within its sampling error (~5 %) of led_cov's."""
    scene = make_scene(seed=25)
    d = scene.data
    opts = CalibrationOptions(frame=frame, predict_poses=0)
    ba = bundle_adjust(d, opts, None, 0.0, {})
    covs = led_covariances(ba, d, opts)
    final = express_in_world_frame(ba, covs, d, opts)
    E = map_error_draws(d, opts, ba, covs, final, np.random.default_rng(0), 800)
    var = E.var(axis=0)
    ana = np.einsum("nii->ni", final.led_cov)
    seen = np.zeros(d.n_leds, dtype=bool)
    seen[ba.seen] = True
    big = seen[:, None] & (ana > 1e-14)
    ratio = var[big] / ana[big]
    assert 0.9 < np.median(ratio) < 1.1, np.median(ratio)
    assert np.percentile(ratio, 99) < 1.35 and np.percentile(ratio, 1) > 0.7


def _prediction(mm: float, deg: float) -> PosePrediction:
    return PosePrediction(
        np.full(20, mm * 1e-3), np.full(20, np.radians(deg)), mm * 3e-4, 0.0, 50, 20
    )


def test_the_grade_needs_the_predicted_pose_error_within_the_requirement(clean):
    """A needs every piece of evidence: a good map with a real bar's unexplained RMS near zero
    and a predicted pose error inside 0.5 mm / 0.1 deg is A; the same with LEDs that can move a
    validation pose past the requirement is not."""
    _, r = clean
    good = dataclasses.replace(r, prediction=_prediction(0.2, 0.01))
    assert r.bar_evidence.excess_rms_m < 0.05e-3
    assert 0.7 <= r.summary.whitened_rms <= 1.3
    assert grade(good)[0] == "A", grade(good)
    assert grade(dataclasses.replace(r, prediction=_prediction(0.7, 0.01)))[0] == "B"
    assert grade(dataclasses.replace(r, prediction=_prediction(0.2, 0.15)))[0] == "B"
    letter, why = grade(dataclasses.replace(r, prediction=_prediction(1.2, 0.01)))
    assert letter == "C" and "prediction" in why
    held = {"bar_max_m": 0.8e-3, "residual_rms_median": 1.0}
    assert grade(good, held)[0] == "B"
