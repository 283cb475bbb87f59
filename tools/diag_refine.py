"""Scratch diagnosis of the moved-LED refinement (not a product tool).

    .venv/bin/python tools/diag_refine.py --seeds 1-2 --methods scaat,isam2
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from bench_tracking_robust import _seeds, case_options, method_options  # noqa: E402


def quat(R):
    from hiball_graph.geometry import quat_from_rotation

    return tuple(float(x) for x in quat_from_rotation(R))


def wls_led(views, tc, model, obs, d0, poses):
    """Gauss-Newton LED from sightings obs [(view, u, v, sigma)] at poses [(q, x)]."""
    from hiball_graph.kernels import ideal_one, project_one, rot_from_quat

    d = np.array(d0, float)
    for _ in range(5):
        A = np.zeros((3, 3))
        b = np.zeros(3)
        for (view, u, v, sig), (q, x) in zip(obs, poses):
            if model.tables:
                r = np.array(rot_from_quat(*q)).reshape(3, 3)
                c = r @ np.asarray(model.view_centres[view]) + x
                u, v = ideal_one(tc, view, u, v, float(np.linalg.norm(d - c)))
            (pu, pv), depth, Hl = project_one(views, view, q, list(x), d.tolist())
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
    est_t, est_p, est_R = [], [], []
    for sg in iter_sightings(s.t, s.led_id, s.view, s.uv, s.sigma):
        j = sg.led_id
        if j in moved:
            act = tr.refinement.active if name == "isam2" else tr.active
            a = j in act
        e = tr.process(sg)
        if e is not None:
            est_t.append(e.t)
            est_p.append(e.p)
            est_R.append(e.R)
        if j in moved:
            rec[j].append((sg.t, int(tr.last_reason), a, sg.view, sg.u, sg.v, sg.sigma))
    tr.finish()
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
        # oracle: WLS of this LED from its accepted sightings while active, true poses vs
        # tracker poses (nearest output, linearly interpolated position)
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
        # tracker's filtered pose at the sighting (nearest output before/after, position interp)
        k = np.clip(np.searchsorted(est_t, ta), 1, len(est_t) - 1)
        w = (ta - est_t[k - 1]) / np.maximum(est_t[k] - est_t[k - 1], 1e-9)
        pe = est_p[k - 1] + w[:, None] * (est_p[k] - est_p[k - 1])
        Re = [est_R[kk] for kk in k]
        est_poses = [(quat(Re[n]), pe[n]) for n in range(len(ta))]
        d_est, _ = wls_led(views, tc, sim.head_model, obs, sim.reference_map[j], est_poses)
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
                oracle_true=np.linalg.norm(d_true - sim.leds_true[j]) * 1e3,
                oracle_true_sig=math.sqrt(np.max(np.diag(cov_true))) * 1e3,
                oracle_est=np.linalg.norm(d_est - sim.leds_true[j]) * 1e3,
                pose_err=float(np.sqrt(np.mean(pos_err**2)) * 1e3) if len(pos_err) else math.nan,
            )
        )
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="1-2")
    ap.add_argument("--methods", default="scaat,isam2")
    ap.add_argument("--duration", type=float, default=60.0)
    a = ap.parse_args()
    methods = a.methods.split(";") if ";" in a.methods else a.methods.split(",")
    cols = ["led", "err", "z2", "sig", "n_acc", "n_gat", "n_flagged", "n_all", "n_ch",
            "t_flag", "t_commit", "t_last", "oracle_true", "oracle_true_sig", "oracle_est",
            "pose_err"]  # fmt: skip
    summary = []
    for seed in _seeds(a.seeds):
        for m in methods:
            rows = run(seed, m, a.duration)
            print(f"\nseed {seed} method {m}")
            print(" ".join(f"{c[:9]:>9s}" for c in cols))
            for r in rows:
                print(" ".join(f"{r[c]:>9.4g}" for c in cols))
            e = np.array([r["err"] for r in rows])
            summary.append(
                (seed, m, e.max(), np.mean(e), np.mean([r["z2"] for r in rows]),
                 np.mean([r["n_acc"] for r in rows]), np.mean([r["n_gat"] for r in rows]),
                 np.mean([r["sig"] for r in rows]),
                 max(r["oracle_true"] for r in rows), max(r["oracle_est"] for r in rows))
            )  # fmt: skip
            sys.stdout.flush()
    print("\nseed method max mean z2 n_acc n_gat sig oracle_true_max oracle_est_max")
    for x in summary:
        print(x[0], f"{x[1]:>8s}", " ".join(f"{v:.4g}" for v in x[2:]))


if __name__ == "__main__":
    main()
