"""The calibration's verdicts: the "inside 3 sigma" fractions of the truth comparison and the
"usable" rules of the summary, on hand-made cases with known answers, and one calibration whose
sigmas are understated (its whitened residuals are ~3 times too wide: not usable)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_calibration_scene import make_scene

from hiball_graph.calibration.evaluation import CHI2_3DOF_9973, consistency
from hiball_graph.calibration.report import grade, human_summary
from hiball_graph.calibration.solve import (
    WHITENED_RMS_LIMIT,
    CalibrationOptions,
    calibrate,
    usability,
)

CONVERGED = "converged (relative or absolute cost decrease below tolerance)"


def test_inside_3_sigma_counts_exactly_three_sigma():
    """Errors at known multiples of their sigma (per axis 0.5 ... 5 sigma): the per-axis
    fraction is the share below 3, the Mahalanobis one the share below chi2(3, 99.73 %)."""
    sigma = np.array([1e-5, 2e-5, 4e-5])
    k = np.array([[0.5, 0.5, 0.5], [2.9, 0.0, 0.0], [3.1, 0.0, 0.0], [3.5, 3.5, 0.0], [5, 0, 0]])
    err = k * sigma
    cov = np.tile(np.diag(sigma**2), (len(k), 1, 1))
    c = consistency(err, cov)
    assert c["fraction_inside_3sigma_per_axis"] == 11 / 15  # 3.1, 3.5, 3.5 and 5 are out
    assert c["fraction_inside_3sigma_per_axis_xyz"] == [2 / 5, 4 / 5, 1.0]
    m2 = np.sum(k**2, axis=1)  # 0.75, 8.41, 9.61, 24.5, 25
    assert np.all((m2 < CHI2_3DOF_9973) == [True, True, True, False, False])
    assert c["fraction_inside_3sigma_mahalanobis"] == 3 / 5
    assert c["mean_mahalanobis_sq"] == pytest.approx(np.mean(m2), rel=1e-12)


def test_usable_needs_whitened_rms_at_most_two():
    assert WHITENED_RMS_LIMIT == 2.0
    ok, why = usability(CONVERGED, 1.9, 0, 1000, True)
    assert ok and why == ("converged; residuals consistent with the sigmas",)
    ok, why = usability(CONVERGED, 2.1, 0, 1000, True)
    assert not ok and "whitened residual RMS 2.10 > 2" in why[0]
    assert not usability(CONVERGED, float("nan"), 0, 1000, True)[0]
    assert not usability(CONVERGED, 1.0, 51, 1000, True)[0]  # > 5 % rejected
    assert usability(CONVERGED, 1.0, 50, 1000, True)[0]
    assert not usability("maximum iterations (100)", 1.0, 0, 1000, True)[0]
    assert not usability(CONVERGED, 1.0, 0, 1000, False)[0]


def test_understated_sigmas_make_the_calibration_not_usable():
    """The scene's sighting sigmas divided by 3: the whitened residuals are ~3x N(0, 1) (the
    scene's own RMS is ~0.77, so ~2.3 here), the rejection threshold follows their spread (few
    removals), and the summary says the sigmas do not fit: grade D. The robust first pass
    widens its kernel to the residuals' spread (else a 3-sigma kernel would take the body of a
    2.3-sigma-wide distribution for outliers); this scene's tail is not Gaussian (a few
    sightings at 10-40 sigma even with the true sigmas), measured 1.3 % left out: bound 2 %."""
    scene = make_scene(seed=12)
    data = dataclasses.replace(scene.data, sigma=scene.data.sigma / 3)
    r = calibrate(data, CalibrationOptions(covariance="none"))
    s = r.summary
    assert 2.1 < s.whitened_rms < 2.6, s.whitened_rms
    assert s.n_removed < 0.02 * s.n_sightings
    assert not s.usable and any("sigmas do not fit" in x for x in s.reasons)
    assert grade(r)[0] == "D"
    honest = calibrate(scene.data, CalibrationOptions(covariance="none"))
    assert honest.summary.usable and grade(honest)[0] in "ABC"


def test_human_summary_prints_the_fractions_it_is_given():
    report = {
        "grade": "A",
        "grade_reason": "r",
        "usable": True,
        "usable_reasons": ["ok"],
        "solver": {"optimizer": "dogleg", "bar": "free", "gauge": "led-priors"}
        | {"initial_cost": 2.0, "final_cost": 1.0, "iterations": 3},
        "sightings": {"used": 10, "removed": 0, "whitened_rms": 1.0},
        "leds": {"seen": 5, "total": 5, "flagged": []},
        "bar": {"max_mm": None},
        "truth": {
            "leds_ceiling_frame": {"rms_mm": 0.05, "max_mm": 0.2}
            | {"fraction_inside_3sigma_all_axes": 0.9973},
            "leds_shape": {"rms_mm": 0.04, "max_mm": 0.1}
            | {"fraction_inside_3sigma_all_axes": 0.998}
            | {"fraction_inside_3sigma_mahalanobis": 0.9985},
        },
        "runtime_s": {"total": 1.0},
    }
    text = human_summary(report)
    assert "99.73 % inside 3 sigma on all axes" in text
    assert "99.80 % inside 3 sigma on all axes, 99.85 % Mahalanobis" in text
    # without covariances the written sigmas are the prior: no 'inside 3 sigma' claim, said so
    text = human_summary(report | {"options": {"covariance": "none"}})
    assert "inside 3 sigma" not in text and "Mahalanobis" not in text
    assert "LED sigmas not computed (--covariance none)" in text


def test_no_covariances_flag_no_led_for_its_prior_sigma():
    """--covariance none leaves every σ at the prior (mm): flagging every LED for it would say
    nothing; only the unseen and the weakly seen are flagged."""
    scene = make_scene(seed=12)
    r = calibrate(scene.data, CalibrationOptions(covariance="none"))
    assert r.led_flags, "the scene has unseen or weakly seen LEDs"
    assert not any("flag limit" in why for why in r.led_flags.values())
    assert len(r.led_flags) < scene.data.n_leds // 2
