"""Thesis-scale calibration benchmark: GTSAM Dog-Leg (+ covariances) vs scipy least_squares.

Simulates a campaign with ``hiball_graph.simulate`` (tools may import the simulator; 2,800 LEDs,
27 bar positions x 16 poses by default), calibrates it with ``calibrate`` (covariances
included, target < 30 s), then solves the *same* cost (projection residuals + LED priors + pose
rotation/translation priors, no rejection, same start) with ``scipy.optimize.least_squares``
(method 'trf', analytic sparse Jacobian), and prints both times, their ratio and both final
costs (½ Σ r², GTSAM's convention).

    .venv/bin/python tools/bench_calibration.py [--positions 27] [--depth 1.65] [--no-scipy]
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


def scipy_solve(
    data: CampaignData, options: CalibrationOptions, max_nfev: int, tol: float
) -> tuple[float, float, object]:
    """(final cost, seconds, OptimizeResult) of the same problem with scipy's trf."""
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
        tr_options={"atol": tol, "btol": tol},
        ftol=tol,
        xtol=tol,
        gtol=tol,
        max_nfev=max_nfev,
    )
    dt = time.perf_counter() - t0
    return 0.5 * float(res.fun @ res.fun), dt, res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--positions", type=int, default=27, choices=(14, 22, 27))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--depth",
        type=float,
        default=1.65,
        help="head depth below the ceiling, m (1.65: ~148 LEDs per pose, the thesis §4.2.3 count)",
    )
    ap.add_argument("--max-nfev", type=int, default=3000, help="scipy evaluation cap")
    ap.add_argument("--tol", type=float, default=1e-12, help="scipy ftol = xtol = gtol")
    ap.add_argument("--no-scipy", action="store_true")
    args = ap.parse_args()
    from sim_campaign import campaign_data  # tools/, beside this script

    from hiball_graph.simulate.static import StaticOptions, simulate_static

    t0 = time.perf_counter()
    sim = simulate_static(
        StaticOptions(n_bar_positions=args.positions, seed=args.seed, head_depth_m=args.depth)
    )
    data = campaign_data(sim, source="bench simulation")
    n_seen = len(np.unique(data.led_id))
    print(
        f"simulated {data.n_poses} poses ({args.positions} bar positions x 16) at "
        f"{args.depth:.2f} m depth: {data.n_sightings} sightings "
        f"({data.n_sightings / data.n_poses:.0f} per pose), {n_seen}/{data.n_leds} LEDs seen, "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    if data.n_sightings < 60_000:
        print(f"  WARNING: {data.n_sightings} < 60,000 sightings (issue 3 asks for at least that)")
    t0 = time.perf_counter()
    r = calibrate(data, CalibrationOptions())
    t_full = time.perf_counter() - t0
    s = r.summary
    rt = s.runtime_s
    solve_s = sum(v for k, v in rt.items() if k.startswith(("build_", "optimize_", "solve_")))
    cov_s = rt.get("covariance", 0.0) + rt.get("frame_covariance", 0.0)
    print(
        f"GTSAM Dog-Leg + rejection + covariances: {t_full:.2f} s "
        f"(gate {rt.get('gate', 0.0):.2f} s; build + solve {solve_s:.2f} s, {s.iterations} it, "
        f"{s.n_removed} rejected; covariances {cov_s:.2f} s = marginals "
        f"{rt.get('covariance', 0.0):.2f} s + frame and shape {rt.get('frame_covariance', 0.0):.2f}"
        f" s; predicted pose error {rt.get('prediction', 0.0):.2f} s); "
        f"{'under' if t_full < 30 else 'OVER'} 30 s; bar max {1e3 * s.bar_max_m:.4f} mm; "
        f"cost {s.final_error:.8g}"
    )
    if args.no_scipy:
        return 0
    # the same cost for both: no rejection, no covariance; GTSAM to a tight tolerance too
    same = CalibrationOptions(
        reject_sigma=0.0, covariance="none", relative_tolerance=1e-12, absolute_tolerance=1e-12
    )
    t0 = time.perf_counter()
    g = calibrate(data, same)
    t_g = time.perf_counter() - t0
    cost_g = g.summary.final_error
    cost_s, t_s, res = scipy_solve(data, same, args.max_nfev, args.tol)
    print("same problem (no rejection, no covariance, same start, cost ½ Σ r²):")
    print(
        f"  GTSAM Dog-Leg  {t_g:8.2f} s  cost {cost_g:.12g}  ({g.summary.iterations} iterations; "
        f"{g.summary.termination})"
    )
    print(
        f"  scipy trf      {t_s:8.2f} s  cost {cost_s:.12g}  ({res.nfev} evaluations, "
        f"{res.njev} Jacobians; status {res.status}: {res.message})"
    )
    print(
        f"  time ratio scipy/GTSAM {t_s / t_g:.1f}; relative cost difference (scipy - GTSAM)/GTSAM "
        f"{(cost_s - cost_g) / cost_g:.2e}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
