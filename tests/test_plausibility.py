"""``hiball_graph.plausibility``: each check passes plausible data and flags the absurd, naming
the file, line, field and value."""

from __future__ import annotations

import numpy as np
import pytest

from hiball_graph import plausibility as pl
from hiball_graph.calibration.problem import campaign_from_dataset
from hiball_graph.ceiling import CeilingLayout
from hiball_graph.head import head_from_dict, head_to_dict, nominal_head
from hiball_graph.simulate.static import StaticOptions, simulate_static, write_static_datasets


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    opts = StaticOptions(layout=CeilingLayout(n_rows=12, strips_per_row=4), n_bar_positions=14)
    sim = simulate_static(opts)
    out = write_static_datasets(sim, tmp_path_factory.mktemp("pl") / "c", "pl")
    return campaign_from_dataset(out / "measurements")


def _sev(findings):
    return [f.severity for f in findings]


def test_a_simulated_campaign_is_plausible(campaign):
    assert pl.campaign_findings(campaign) == []


def test_sigmas_outside_the_physical_range_are_refused():
    s = np.full((10, 2), 1.5e-4)
    assert pl.check_sigmas(s, "s.csv", ("sigma_u", "sigma_v")) == []
    s[4, 1] = 1e-300
    s[6, 1] = 0.5
    (f,) = pl.check_sigmas(s, "s.csv", ("sigma_u", "sigma_v"))
    assert (f.severity, f.line, f.field, f.count) == ("refuse", 6, "sigma_v", 2)
    assert str(f).startswith("s.csv, line 6, field 'sigma_v': 1e-300: ")


def test_a_pose_guess_out_of_the_room_is_refused(campaign):
    t = campaign.initial_t.copy()
    assert pl.check_poses_in_room(t, campaign.nominal_leds, "p.csv") == []
    t[7, 0] += 1000.0
    t[9, 2] = 0.5  # above the ceiling
    found = pl.check_poses_in_room(t, campaign.nominal_leds, "p.csv")
    assert [(f.line, f.field) for f in found] == [(9, "x"), (11, "z")]


def test_a_pose_guess_that_does_not_explain_its_sightings_is_refused(campaign):
    d = campaign
    args = (d.head, d.initial_R, None, d.pose_index, d.view, d.uv, d.sigma)
    leds = d.nominal_leds[d.led_id]

    def check(t):
        a = list(args)
        a[2] = t
        return pl.check_pose_sightings(*a, leds, "p.csv")

    assert check(d.initial_t) == []
    t = d.initial_t.copy()
    t[5] += [0.04, 0.0, 0.0]  # 4 cm: about 0.03 rad at 1.35 m, a warning
    (f,) = check(t)
    assert (f.severity, f.line) == ("warn", 7)
    t[5] += [0.3, 0.0, 0.0]
    (f,) = check(t)
    assert (f.severity, f.line) == ("refuse", 7) and "does not explain" in f.message


def test_bar_lengths_are_checked_against_the_pose_guesses(campaign):
    d = campaign
    items = list(d.bar_lengths.items())
    a = np.array([k[0] for k, _ in items])
    b = np.array([k[1] for k, _ in items])
    length = np.array([v for _, v in items])
    poses = (d.bar_position, d.station, d.orientation_deg, d.initial_t, "p.csv")
    assert pl.check_bar(a, b, length, "b.csv", *poses) == []
    (f,) = pl.check_bar(a, b, length * 4e6, "b.csv", *poses)
    assert (f.file, f.line, f.field, f.count) == ("b.csv", 2, "length_m", len(a))
    (f,) = pl.check_bar(a, b, length * 1.1, "b.csv", *poses)  # 10 % off the guesses
    assert f.severity == "refuse" and "within 5%" in f.message
    one = np.where(d.bar_position <= 0, d.bar_position, -1)  # only bar position 0 remains
    (f,) = pl.check_bar(a, b, length, "b.csv", one, *poses[1:])
    assert (f.file, f.field, f.value) == ("p.csv", "bar_position", 1)


def test_timestamps():
    t = np.arange(100) * 5e-4
    assert pl.check_timestamps(t, "s.csv") == []
    dup = t.copy()
    dup[[10, 20]] = dup[[9, 19]]
    (f,) = pl.check_timestamps(dup, "s.csv")
    assert (f.severity, f.line, f.count) == ("warn", 12, 2)
    assert _sev(pl.check_timestamps(np.zeros(100), "s.csv")) == ["refuse"]
    half = np.repeat(t[:40], 3)[:100]
    assert _sev(pl.check_timestamps(half, "s.csv")) == ["refuse"]  # mostly repeats
    gap = t.copy()
    gap[50:] += 5.0
    (f,) = pl.check_timestamps(gap, "s.csv")
    assert (f.severity, f.line) == ("warn", 52) and "gap" in f.message
    assert _sev(pl.check_count(1, pl.MIN_TRACKING_SIGHTINGS, "s.csv", "sightings")) == ["refuse"]


def test_maps():
    xyz = np.random.default_rng(0).uniform(0, 5, (20, 3))
    assert pl.check_map(xyz, np.full((20, 3), 1e-4), "m.csv") == []
    big = xyz.copy()
    big[3, 1] = 1e300
    (f,) = pl.check_map(big, None, "m.csv")
    assert (f.line, f.field) == (5, "y")
    found = pl.check_map(xyz, np.full((20, 3), 5.0), "m.csv")
    assert [f.field for f in found] == ["sx", "sy", "sz"]
    line = np.outer(np.arange(5.0), [1.0, 0.0, 0.0])
    assert _sev(pl.check_map(line, None, "m.csv")) == ["refuse"]


def _head(edit):
    d = head_to_dict(nominal_head())
    edit(d)
    return head_from_dict(d, "h.json")


def test_head_is_a_camera_for_every_view():
    assert pl.check_head(nominal_head(), "h.json") == []

    def negative(d):
        d["views"][3]["alpha"] *= -1

    (f,) = pl.check_head(_head(negative), "h.json")
    assert (f.file, f.field) == ("h.json: views[3]", "alpha")

    def far_principal(d):
        d["views"][8]["v0"] = 500.0

    (f,) = pl.check_head(_head(far_principal), "h.json")
    assert (f.file, f.field) == ("h.json: views[8]", "v0")

    def lens_far(d):
        d["lenses"][2]["centre_m"] = [2.0, 0.0, 0.0]

    (f,) = pl.check_head(_head(lens_far), "h.json")
    assert f.file == "h.json: lenses[2]"


def test_refuse_or_warnings():
    warn = pl.Finding("warn", "f", 2, "t", 1.0, "hm")
    refuse = pl.Finding("refuse", "f", 3, "t", 1.0, "no")
    assert pl.refuse_or_warnings([warn]) == [warn]
    with pytest.raises(pl.PlausibilityError, match=r"^f, line 3, field 't': 1: no \(and 1 more"):
        pl.refuse_or_warnings([warn, refuse, refuse])
    with pytest.raises(ValueError):
        pl.Finding("maybe", "f", None, None, None, "x")
