"""Diagnosis of the moved-LED map refinement, per moved LED and method (docs/tracking.md: LED
health): why one tracker's refined LEDs end further off than the other's.

    taskset -c 0 .venv/bin/python tools/diag_map_refinement.py --seeds 1-6 --methods 'scaat;isam2'

Streams: the robustness benchmark's ``moved-refine`` case (20 LEDs moved 5 mm, 60 s; tuning
seeds 1-6). Per moved LED: its final error (mm) and sum_k (e_k / sigma_k)^2 (``z2``), its final
largest sigma (mm), the sightings accepted while it was under re-estimation (``n_acc``) and
gated (``n_gat``), the sightings its map change counts (``n_ch``), the time of its flag and of
its commit back to the map (nan: unfinished), its last sighting; ``oracle``: the same LED solved
by weighted least squares from the same accepted sightings (up to its commit) at the TRUE poses
(the error the sensor noise alone leaves for those sightings) and its sigma; ``pose_err``: RMS
position error (mm) of the tracker's estimates at those sightings (interpolated between
outputs). Then pooled figures per method and, against the first method, the per-LED differences
split by whether the other method committed the LED from fewer, as many or more sightings.
Truth is read here (a diagnosis, not an estimator).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from bench_tracking_robust import _seeds, case_options, method_options


def quat(R):
    from hiball_graph.geometry import quat_from_rotation

    return tuple(float(x) for x in quat_from_rotation(R))


def wls_led(views, tc, model, obs, d0, poses):
    """Gauss-Newton LED from sightings obs [(view, u, v, sigma)] at poses [(q, x)]."""
    from hiball_graph.kernels import ideal_one, project_one, rot_from_quat

    d = np.array(d0, float)
    if len(obs) < 2:
        return d * np.nan, np.full((3, 3), np.nan)
    for _ in range(5):
        A = np.zeros((3, 3))
        b = np.zeros(3)
        for (view, u, v, sig), (q, x) in zip(obs, poses):
            if model.tables:
                r = np.array(rot_from_quat(*q)).reshape(3, 3)
                c = r @ np.asarray(model.view_centres[view]) + x
                u, v = ideal_one(tc, view, u, v, float(np.linalg.norm(d - c)))
            (pu, pv), _depth, Hl = project_one(views, view, q, list(x), d.tolist())
            J = -np.array(Hl).reshape(2, 6)[:, :3]
            r_ = np.array([u - pu, v - pv])
            A += J.T @ J / sig**2
            b += J.T @ r_ / sig**2
        dd = np.linalg.solve(A, b)
        d += dd
    return d, np.linalg.inv(A)


_SIM = {}


def run(seed, method, duration):
    from hiball_graph.kernels import TableConstants, ViewConstants
    from hiball_graph.simulate.trajectory import simulate_trajectory
    from hiball_graph.tracking.common import LedMap, iter_sightings
    from hiball_graph.tracking.pipeline import make_tracker

    if seed not in _SIM:
        _SIM.clear()
        _SIM[seed] = simulate_trajectory(case_options("moved-refine", seed, duration, "sinusoid"))
    sim = _SIM[seed]
    leds = LedMap(sim.reference_map, sim.reference_sigma)
    s = sim.stream
    name, opts = method_options(method)
    opts.update({"refine_map": True} if name == "isam2" else {"autocalibrate": True})
    tr = make_tracker(name, sim.head_model, leds, **opts)
    moved = set(int(j) for j in sim.moved_leds)
    rec = {j: [] for j in moved}  # (t, reason, active_before, view, u, v, sigma)
    est_t, est_p = [], []
    c0 = time.thread_time()
    for sg in iter_sightings(s.t, s.led_id, s.view, s.uv, s.sigma):
        j = sg.led_id
        if j in moved:
            act = tr.refinement.active if name == "isam2" else tr.active
            a = j in act
        e = tr.process(sg)
        if e is not None:
            est_t.append(e.t)
            est_p.append(e.p)
        if j in moved:
            rec[j].append((sg.t, int(tr.last_reason), a, sg.view, sg.u, sg.v, sg.sigma))
    tr.finish()
    cpu = time.thread_time() - c0  # (includes this loop's bookkeeping: a lower bound)
    est_t = np.array(est_t)
    est_p = np.array(est_p)
    ref = tr.refined_map()
    changes = {}
    for c in tr.map_changes:
        changes.setdefault(c.led_id, []).append(c)
    flags = tr.health.first_flag_times()
    views = ViewConstants(sim.head_model)
    tc = TableConstants(sim.head_model)
    rows = []
    for j in sorted(moved):
        r = rec[j]
        tt = np.array([x[0] for x in r])
        reason = np.array([x[1] for x in r])
        act = np.array([x[2] for x in r])
        acc = act & (reason == 2)
        gat = act & (reason == 3)
        err = ref.positions[j] - sim.leds_true[j]
        sig = ref.sigma[j]
        ch = changes.get(j, [])
        t_commit = ch[0].t if ch and ch[0].kind == "reestimated" else math.nan
        n_ch = ch[0].n_sightings if ch else -1
        # oracle: WLS of this LED from its accepted sightings while active at the true poses
        obs = [(x[3], x[4], x[5], x[6]) for x, a in zip(r, acc) if a]
        ta = tt[acc]
        if len(ta) > 0 and not math.isnan(t_commit):
            use = ta <= t_commit + 1e-9
        else:
            use = np.ones(len(ta), bool)
        obs = [o for o, u in zip(obs, use) if u]
        ta = ta[use]
        R, p, _, _ = sim.motion.sample(ta)
        true_poses = [(quat(R[k]), p[k]) for k in range(len(ta))]
        d_true, cov_true = wls_led(views, tc, sim.head_model, obs, sim.reference_map[j], true_poses)
        # the tracker's position at the sightings (outputs interpolated)
        k = np.clip(np.searchsorted(est_t, ta), 1, len(est_t) - 1)
        w = (ta - est_t[k - 1]) / np.maximum(est_t[k] - est_t[k - 1], 1e-9)
        pe = est_p[k - 1] + w[:, None] * (est_p[k] - est_p[k - 1])
        pos_err = np.linalg.norm(pe - p, axis=1)
        rows.append(
            dict(
                led=j,
                err=np.linalg.norm(err) * 1e3,
                z2=float(np.sum((err / sig) ** 2)),
                sig=sig.max() * 1e3,
                n_acc=int(acc.sum()),
                n_gat=int(gat.sum()),
                n_flagged=int(np.sum(reason == 7)),
                n_all=len(r),
                n_ch=n_ch,
                t_flag=flags.get(j, math.nan),
                t_commit=t_commit,
                t_last=tt[-1] if len(tt) else math.nan,
                oracle=np.linalg.norm(d_true - sim.leds_true[j]) * 1e3,
                oracle_sig=math.sqrt(np.max(np.diag(cov_true))) * 1e3,
                sightings_per_cpu_s=len(s) / cpu,
                pose_err=float(np.sqrt(np.mean(pos_err**2)) * 1e3) if len(pos_err) else math.nan,
            )
        )
    return rows


def pooled(rows: dict, methods: list[str], seeds: list[int]) -> None:
    """Pooled figures per method; per-LED differences against the first method."""
    for m in methods:
        R = [rows[(s, m)] for s in seeds]
        e = np.array([r["err"] for rr in R for r in rr])
        z2 = np.array([r["z2"] for rr in R for r in rr])
        worst = " ".join(f"{max(r['err'] for r in rr):.3f}" for rr in R)
        print(
            f"{m}: worst per seed {worst} mm; pooled mean {e.mean():.4f}, RMS "
            f"{np.sqrt(np.mean(e**2)):.4f} mm, mean z2 {z2.mean():.2f}, beyond 11.34 "
            f"{np.mean(z2 > 11.34) * 100:.1f} %, mean sigma "
            f"{np.mean([r['sig'] for rr in R for r in rr]):.4f} mm, mean n_ch "
            f"{np.mean([r['n_ch'] for rr in R for r in rr]):.1f}, gated "
            f"{sum(r['n_gat'] for rr in R for r in rr)}, oracle RMS "
            f"{np.sqrt(np.nanmean([r['oracle'] ** 2 for rr in R for r in rr])):.4f} mm, "
            f"{min(rr[0]['sightings_per_cpu_s'] for rr in R):.0f}+ sightings/s CPU"
        )
    base = methods[0]
    for m in methods[1:]:
        a = [r for s in seeds for r in rows[(s, m)]]
        b = [r for s in seeds for r in rows[(s, base)]]
        d = np.array([x["err"] - y["err"] for x, y in zip(a, b)])
        dn = np.array([x["n_ch"] - y["n_ch"] for x, y in zip(a, b)])
        ratio = np.array([x["sig"] / y["sig"] for x, y in zip(a, b)])
        print(
            f"{m} - {base}: mean error difference {d.mean():.4f} mm (se {d.std() / np.sqrt(len(d)):.4f})"
        )
        for name, sel in (("fewer", dn < 0), ("as many", dn == 0), ("more", dn > 0)):
            if sel.any():
                print(
                    f"  committed from {name} sightings: {sel.mean() * 100:.0f} % of the LEDs, "
                    f"error difference {d[sel].mean():+.4f} mm, sigma ratio {ratio[sel].mean():.3f}"
                )


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1-6")
    ap.add_argument("--methods", default="scaat;isam2", help="as the robustness benchmark's")
    ap.add_argument("--duration", type=float, default=60.0)
    a = ap.parse_args()
    methods = a.methods.split(";") if ";" in a.methods else a.methods.split(",")
    cols = ["led", "err", "z2", "sig", "n_acc", "n_gat", "n_flagged", "n_all", "n_ch",
            "t_flag", "t_commit", "t_last", "oracle", "oracle_sig", "pose_err"]  # fmt: skip
    rows = {}
    seeds = _seeds(a.seeds)
    for seed in seeds:
        for m in methods:
            rows[(seed, m)] = run(seed, m, a.duration)
            print(f"\nseed {seed} method {m}")
            print(" ".join(f"{c[:9]:>9s}" for c in cols))
            for r in rows[(seed, m)]:
                print(" ".join(f"{r[c]:>9.4g}" for c in cols))
            sys.stdout.flush()
    print()
    pooled(rows, methods, seeds)


if __name__ == "__main__":
    main()
