"""Why a track is bad, from what the tracker decided (docs/tracking.md: review).

``diagnose`` reads a run's decisions (``decisions.DecisionLog``) and says: the periods without a
confirmed track (from the start, or from each loss (for a gap in the stream: from its last
sighting before the gap), to the next confirmation) and their total,
the share of tested sightings rejected, the median whitened innovation sqrt(d2) against its
expected value (sqrt(2 ln 2) = 1.18 for innovations as the tracker predicts them), the LEDs
flagged, and findings in plain words; "the map does not fit" when most tested sightings are
rejected (or the innovations are several times their expected size, or no start-up burst fits),
which makes the track not usable. ``led_table`` gives per-LED sighting, test and rejection counts with the LED test's state.
"""

from __future__ import annotations

import math

import numpy as np

from hiball_graph.tracking.decisions import DecisionLog

__all__ = ["EXPECTED_MEDIAN_WHITENED", "diagnose", "led_table"]

EXPECTED_MEDIAN_WHITENED = math.sqrt(2.0 * math.log(2.0))  # median of sqrt(chi-square 2 dof)
MAP_MISFIT_SHARE = 0.5  # rejected share of the tested sightings above which the map does not fit
MAP_MISFIT_RATIO = 3.0  # or the median whitened innovation over its expected value


def diagnose(log: DecisionLog, t_end: float | None = None) -> dict:
    """The findings of a run (module docstring), JSON-ready."""
    n = log.n
    t = log.t[:n]
    t0 = float(t[0]) if n else 0.0
    t_end = float(t[-1]) if t_end is None and n else float(t_end or 0.0)
    tested = log.tested
    rejected = log.rejected & tested
    n_tested = int(tested.sum())
    share = float(rejected.sum() / n_tested) if n_tested else math.nan
    w = log.whitened
    w = w[np.isfinite(w)]
    median_w = float(np.median(w)) if len(w) else math.nan
    ratio = median_w / EXPECTED_MEDIAN_WHITENED if len(w) else math.nan
    # periods without a confirmed track: start -> first confirmation, each loss -> the next
    periods, since, causes = [], t0, []
    for e in log.events:
        if e.kind == "confirmed" and since is not None:
            periods.append([since, e.t])
            since = None
        elif e.kind == "lost":
            causes.append(e.cause.split(" of ")[0] if e.cause.startswith("gap") else e.cause)
            if since is None:
                since = float(e.data.get("since", e.t))
    if since is not None:
        periods.append([since, t_end])
    no_track = float(sum(b - a for a, b in periods))
    flagged = sorted({e.led_id for e in log.events if e.kind == "led_flagged"})
    refused = [e.cause.split(":")[0] for e in log.events if e.kind == "burst_refused"]
    starts = sum(e.kind in ("initialized", "reinitialized") for e in log.events)
    findings = []
    misfit = n_tested >= 50 and (
        share > MAP_MISFIT_SHARE or (math.isfinite(ratio) and ratio > MAP_MISFIT_RATIO)
    )
    if not starts and len(refused) >= 10:
        misfit = True
        common = max(set(refused), key=refused.count)
        findings.append(
            f"the map does not fit: no start-up burst fits it ({len(refused)} refused, most "
            f"often: {common}); check that the map was calibrated for this ceiling (same frame, "
            "same LEDs) and that the head model is this head's"
        )
    elif misfit:
        findings.append(
            f"the map does not fit: {100 * share:.0f} % of the {n_tested} tested sightings were "
            f"rejected and the median innovation is {ratio:.1f} times its expected size; check "
            "that the map was calibrated for this ceiling (same frame, same LEDs) and that the "
            "head model is this head's"
        )
    elif n_tested and share > 0.05:
        findings.append(f"{100 * share:.1f} % of the tested sightings were rejected")
    if math.isfinite(ratio) and not misfit and ratio > 1.3:
        findings.append(
            f"the median innovation is {ratio:.2f} times its expected size: the stated sigmas, "
            "the map or the head model are optimistic"
        )
    span = max(t_end - t0, 1e-9)
    losses = sum(e.kind == "lost" for e in log.events)
    if losses or no_track > 0.05 * span:
        what = "; ".join(sorted(set(causes))) if causes else "never confirmed"
        findings.append(
            f"{losses} losses, {no_track:.2f} s of {span:.2f} s without a confirmed track ({what})"
        )
    if flagged:
        findings.append(
            f"{len(flagged)} LEDs flagged (consistently rejected; see the events): "
            + ", ".join(str(j) for j in flagged[:20])
            + (" ..." if len(flagged) > 20 else "")
        )
    return {
        "tested": n_tested,
        "rejected_share": share,
        "median_whitened": median_w,
        "expected_median_whitened": EXPECTED_MEDIAN_WHITENED,
        "median_whitened_ratio": ratio,
        "no_track_periods_s": periods,
        "no_track_s": no_track,
        "losses": int(losses),
        "leds_flagged": flagged,
        "bursts_refused": len(refused),
        "map_does_not_fit": bool(misfit),
        "findings": findings,
    }


def led_table(log: DecisionLog, health, n_leds: int) -> dict[str, np.ndarray]:
    """Per LED (n_leds,): sightings, tested, used, rejected (from the decisions), flagged now,
    times flagged and the last value of the LED test (``health.LedHealth``)."""
    led = log.led_id[: log.n].astype(np.int64)
    c = health.counts()
    return {
        "led_id": np.arange(n_leds),
        "sightings": np.bincount(led, minlength=n_leds),
        "tested": np.bincount(led[log.tested], minlength=n_leds),
        "used": np.bincount(led[log.accepted], minlength=n_leds),
        "rejected": np.bincount(led[log.rejected], minlength=n_leds),
        "flagged": c["flagged"].astype(np.int64),
        "times_flagged": c["times_flagged"],
        "test_T": c["T"],
    }
