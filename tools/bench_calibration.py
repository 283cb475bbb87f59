"""Thesis-scale calibration benchmark: GTSAM Dog-Leg (+ covariances) vs scipy least_squares.

Simulates a campaign with ``hiball_graph.simulate`` (tools may import the simulator; 2,800 LEDs,
27 bar positions x 16 poses by default), calibrates it with ``calibrate`` (covariances
included, target < 30 s), then solves the *same* cost (projection residuals + LED priors + pose
rotation/translation priors, no rejection, same start) with ``scipy.optimize.least_squares``
(method 'trf', analytic sparse Jacobian), and prints both times, their ratio and both final
costs (½ Σ r², GTSAM's convention).

    .venv/bin/python tools/bench_calibration.py [--positions 27] [--seed 0] [--no-scipy]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares

from hiball_graph.calibration.problem import CampaignData
from hiball_graph.calibration.solve import CalibrationOptions, calibrate
from hiball_graph.geometry import skew, so3_exp
from hiball_graph.head import project


def so3_right_jacobian(r: np.ndarray) -> np.ndarray:
    """Jr(r) (N, 3, 3): Exp(r + dr) = Exp(r) Exp(Jr dr)."""
    th = np.linalg.norm(r, axis=1)[:, None, None]
    K = skew(r)
    small = th < 1e-8
    s = np.where(small, 1.0, th)
    a = np.where(small, 0.5, (1 - np.cos(s)) / s**2)
    b = np.where(small, 1.0 / 6.0, (s - np.sin(s)) / s**3)
    return np.eye(3) - a * K + b * (K @ K)


def scipy_solve(data: CampaignData, options: CalibrationOptions) -> tuple[float, float, int]:
    """(final cost, seconds, nfev) of the same problem with scipy's trf."""
    P, n, N = data.n_poses, data.n_leds, data.n_sightings
    seen = np.unique(data.led_id)
    col_of_led = -np.ones(n, dtype=np.int64)
    col_of_led[seen] = 6 * P + 3 * np.arange(len(seen))
    x0 = np.concatenate([np.zeros(3 * P), data.initial_t.ravel(), data.nominal_leds[seen].ravel()])
    sr, st, sl = (
        options.pose_prior_sigma_rot_rad,
        options.pose_prior_sigma_trans_m,
        options.led_prior_sigma_m,
    )
    pi, lj = data.pose_index, data.led_id

    def unpack(x):
        r = x[: 3 * P].reshape(P, 3)
        t = x[3 * P : 6 * P].reshape(P, 3)
        leds = data.nominal_leds.copy()
        leds[seen] = x[6 * P :].reshape(-1, 3)
        return r, data.initial_R @ so3_exp(r), t, leds

    def fun(x):
        r, R, t, leds = unpack(x)
        uv = project(data.head, data.view, R[pi], t[pi], leds[lj]).uv
        return np.concatenate(
            [
                ((uv - data.uv) / data.sigma).ravel(),
                (r / sr).ravel(),
                ((t - data.initial_t) / st).ravel(),
                ((leds[seen] - data.nominal_leds[seen]) / sl).ravel(),
            ]
        )

    rows_s = np.repeat(np.arange(2 * N), 12).reshape(N, 2, 12)

    def jac(x):
        r, R, t, leds = unpack(x)
        pr = project(data.head, data.view, R[pi], t[pi], leds[lj], jacobians=True)
        w = 1.0 / data.sigma[:, :, None]
        Jr = so3_right_jacobian(r)[pi]
        J_rot = (pr.J_pose[:, :, :3] @ Jr) * w
        J_t = (pr.J_pose[:, :, 3:] @ np.swapaxes(R[pi], 1, 2)) * w
        J_l = pr.J_point * w
        cols = np.concatenate(
            [
                3 * pi[:, None] + np.arange(3),
                3 * P + 3 * pi[:, None] + np.arange(3),
                col_of_led[lj][:, None] + np.arange(3),
            ],
            axis=1,
        )  # (N, 9)
        vals = np.concatenate([J_rot, J_t, J_l], axis=2)  # (N, 2, 9)
        rows = rows_s[:, :, :9]
        cols2 = np.broadcast_to(cols[:, None, :], (N, 2, 9))
        m0 = 2 * N
        k = np.arange(3 * P)
        kl = np.arange(3 * len(seen))
        all_rows = np.concatenate([rows.ravel(), m0 + k, m0 + 3 * P + k, m0 + 6 * P + kl])
        all_cols = np.concatenate([cols2.ravel(), k, 3 * P + k, 6 * P + kl])
        all_vals = np.concatenate(
            [vals.ravel(), np.full(3 * P, 1 / sr), np.full(3 * P, 1 / st), np.full(len(kl), 1 / sl)]
        )
        m = m0 + 6 * P + 3 * len(seen)
        return sp.csr_matrix((all_vals, (all_rows, all_cols)), shape=(m, len(x)))

    t0 = time.perf_counter()
    res = least_squares(
        fun,
        x0,
        jac=jac,
        method="trf",
        x_scale="jac",
        tr_solver="lsmr",
        ftol=1e-12,
        xtol=1e-12,
        gtol=1e-12,
        max_nfev=200,
    )
    dt = time.perf_counter() - t0
    return 0.5 * float(res.fun @ res.fun), dt, int(res.nfev)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--positions", type=int, default=27, choices=(14, 22, 27))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--depth", type=float, default=1.35)
    ap.add_argument("--no-scipy", action="store_true")
    args = ap.parse_args()
    from hiball_graph.simulate.static import StaticOptions, simulate_static

    t0 = time.perf_counter()
    sim = simulate_static(
        StaticOptions(n_bar_positions=args.positions, seed=args.seed, head_depth_m=args.depth)
    )
    data = CampaignData(
        head=sim.head_model,
        layout=sim.options.layout,
        nominal_leds=sim.nominal_leds,
        pose_ids=np.arange(len(sim.initial_t)),
        initial_R=sim.initial_R,
        initial_t=sim.initial_t,
        bar_position=sim.pose_bar_position,
        station=sim.pose_station,
        orientation_deg=sim.pose_orientation_deg,
        bar_lengths={(a, b): length for a, b, length in sim.bar_lengths},
        pose_index=sim.sighting_pose,
        led_id=sim.sighting_led,
        view=sim.sighting_view,
        uv=sim.uv,
        sigma=sim.sem,
        source="bench simulation",
    )  # the nominal head without tables: measured == ideal
    print(
        f"simulated {data.n_poses} poses, {data.n_sightings} sightings, {data.n_leds} LEDs "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    t0 = time.perf_counter()
    r = calibrate(data, CalibrationOptions())
    t_full = time.perf_counter() - t0
    s = r.summary
    print(
        f"GTSAM Dog-Leg + rejection + covariances: {t_full:.2f} s ({s.runtime_s}); "
        f"bar max {1e3 * s.bar_max_m:.4f} mm; cost {s.final_error:.8g}"
    )
    if args.no_scipy:
        return 0
    same = CalibrationOptions(reject_sigma=0.0, covariance="none")
    t0 = time.perf_counter()
    g = calibrate(data, same)
    t_g = time.perf_counter() - t0
    cost_s, t_s, nfev = scipy_solve(data, same)
    print(
        f"same problem (no rejection, no covariance): GTSAM {t_g:.2f} s, cost "
        f"{g.summary.final_error:.10g} ({g.summary.iterations} it); scipy trf {t_s:.2f} s, "
        f"cost {cost_s:.10g} ({nfev} evaluations); time ratio scipy/GTSAM {t_s / t_g:.1f}; "
        f"relative cost difference {(cost_s - g.summary.final_error) / g.summary.final_error:.2e}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
