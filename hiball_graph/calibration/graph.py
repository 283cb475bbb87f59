"""Factor-graph assembly of the ceiling calibration (docs/system.md: calibration, thesis §4.1-4.2, §5.2).

Small functions, each returning a ``NonlinearFactorGraph`` (or ``Values``), assembled by
``solve``. Variables: ``L(j)`` LED j (Point3, W, m) for every LED with at least one active
sighting; ``X(i)`` head pose i (Pose3, world_from_head) for every pose index i; with the
constrained bar, ``T(o, s)`` the station-0 -> station-s translation of plate orientation o
(Point3, m, in the station-0 head frame). Placements come from ``bar.placements``.
"""

from __future__ import annotations

import gtsam
import numpy as np

from hiball_graph.bar import placements
from hiball_graph.calibration.problem import CampaignData
from hiball_graph.factors.bar import bar_range_factor, station_translation_factor
from hiball_graph.factors.priors import led_prior, pose_prior
from hiball_graph.factors.projection import ViewCameras, projection_factor, sighting_noise
from hiball_graph.keys import L, T, X


def bar_groups(data: CampaignData) -> dict[tuple[int, int], dict[int, int]]:
    """{(bar_position, orientation_deg): {station: pose index}} of the poses on the bar."""
    return placements(data.bar_position, data.orientation_deg, data.station, data.pose_ids)


def to_pose3(R: np.ndarray, t: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(np.asarray(R, dtype=float)), gtsam.Point3(*np.asarray(t, float)))


def sighting_factors(
    data: CampaignData,
    cameras: ViewCameras,
    active: np.ndarray,
    robust: str = "none",
    robust_threshold: float = 3.0,
) -> gtsam.NonlinearFactorGraph:
    """One projection factor per active sighting."""
    graph = gtsam.NonlinearFactorGraph()
    for n in np.flatnonzero(active):
        graph.add(
            projection_factor(
                cameras,
                int(data.view[n]),
                data.uv[n],
                sighting_noise(data.sigma[n], robust, robust_threshold),
                X(int(data.pose_index[n])),
                L(int(data.led_id[n])),
            )
        )
    return graph


def led_prior_factors(
    data: CampaignData, led_ids: np.ndarray, sigma_m: float | np.ndarray
) -> gtsam.NonlinearFactorGraph:
    """A prior at the nominal position on each LED of ``led_ids``: ``sigma_m`` (m) a number
    (isotropic, the same for all) or per axis (3,) (the same for all)."""
    graph = gtsam.NonlinearFactorGraph()
    sig = np.asarray(sigma_m, dtype=float)
    if sig.ndim == 0 or np.all(sig == sig.reshape(-1)[0]):
        sig = float(sig.reshape(-1)[0])
    for j in led_ids:
        graph.add(led_prior(L(int(j)), data.nominal_leds[int(j)], sig))
    return graph


def pose_prior_factors(
    data: CampaignData, sigma_rot_rad: float | np.ndarray, sigma_trans_m: float | np.ndarray
) -> gtsam.NonlinearFactorGraph:
    """Rotation and translation priors at the initial guess of every pose."""
    graph = gtsam.NonlinearFactorGraph()
    sr = np.broadcast_to(np.asarray(sigma_rot_rad, dtype=float), (data.n_poses,))
    st = np.broadcast_to(np.asarray(sigma_trans_m, dtype=float), (data.n_poses,))
    for i in range(data.n_poses):
        for f in pose_prior(
            X(i), to_pose3(data.initial_R[i], data.initial_t[i]), float(sr[i]), float(st[i])
        ):
            graph.add(f)
    return graph


def first_pose_gauge(data: CampaignData, sigma: float = 1e-7) -> gtsam.NonlinearFactorGraph:
    """The thesis's gauge (§4.1): the first pose held at its initial guess."""
    graph = gtsam.NonlinearFactorGraph()
    if data.n_poses:
        graph.add(
            gtsam.PriorFactorPose3(
                X(0),
                to_pose3(data.initial_R[0], data.initial_t[0]),
                gtsam.noiseModel.Isotropic.Sigma(6, sigma),
            )
        )
    return graph


def initial_bar_translations(data: CampaignData) -> dict[tuple[int, int], np.ndarray]:
    """{(orientation_deg, station): T} initial guesses (thesis §4.2.1): the mean over bar
    positions of the station-0 -> station-s translation of the initial poses, in the station-0
    head frame, scaled to the known length of (0, s) when the bar table gives it."""
    sums: dict[tuple[int, int], list[np.ndarray]] = {}
    for (_, ori), stations in bar_groups(data).items():
        if 0 not in stations:
            continue
        i0 = stations[0]
        for s, i in stations.items():
            if s == 0:
                continue
            rel = data.initial_R[i0].T @ (data.initial_t[i] - data.initial_t[i0])
            sums.setdefault((ori, s), []).append(rel)
    out = {}
    for (ori, s), rels in sums.items():
        mean = np.mean(rels, axis=0)
        length = data.bar_lengths.get((0, s))
        if length is not None:
            mean = mean * (length / np.linalg.norm(mean))
        out[(ori, s)] = mean
    return out


def constrained_bar_factors(
    data: CampaignData,
    sigma_rot_rad: float,
    sigma_trans_m: float,
    range_sigma_m: float | None,
) -> gtsam.NonlinearFactorGraph:
    """Thesis eq. 4.26: X_s = X_0 ∘ Pose3(I, T(k)) for every placement, plus (optionally) the
    known station distances as range factors on the poses."""
    graph = gtsam.NonlinearFactorGraph()
    for (_, ori), stations in sorted(bar_groups(data).items()):
        if 0 in stations:
            for s, i in stations.items():
                if s != 0:
                    graph.add(
                        station_translation_factor(
                            X(stations[0]),
                            X(i),
                            T(ori, s),
                            sigma_rot_rad,
                            sigma_trans_m,
                        )
                    )
        if range_sigma_m is not None:
            graph.push_back(bar_range_factors(data, stations, range_sigma_m))
    return graph


def bar_range_factors(
    data: CampaignData, stations: dict[int, int], sigma_m: float
) -> gtsam.NonlinearFactorGraph:
    """Known distances between the poses of one placement ({station: pose index})."""
    graph = gtsam.NonlinearFactorGraph()
    for (a, b), length in sorted(data.bar_lengths.items()):
        if a in stations and b in stations:
            graph.add(bar_range_factor(X(stations[a]), X(stations[b]), length, sigma_m))
    return graph


def initial_values(
    data: CampaignData,
    led_ids: np.ndarray,
    R: np.ndarray | None = None,
    t: np.ndarray | None = None,
    leds: np.ndarray | None = None,
    bar_translations: dict[tuple[int, int], np.ndarray] | None = None,
) -> gtsam.Values:
    """Values: LEDs at ``leds`` (default nominal), poses at (R, t) (default initial guesses)."""
    R = data.initial_R if R is None else R
    t = data.initial_t if t is None else t
    leds = data.nominal_leds if leds is None else leds
    values = gtsam.Values()
    for i in range(data.n_poses):
        values.insert(X(i), to_pose3(R[i], t[i]))
    for j in led_ids:
        values.insert(L(int(j)), np.asarray(leds[int(j)], dtype=float))
    for (ori, s), v in (bar_translations or {}).items():
        values.insert(T(ori, s), np.asarray(v, dtype=float))
    return values
