"""Small simulated campaigns for the tests of the models beyond the thesis (not a test module).

``campaign_data`` turns an in-memory ``StaticSimulation`` into the ``CampaignData`` the
calibration reads (what ``campaign_from_dataset`` gives from its files), with the head the
user has (``head``, default the simulation's).
"""

from __future__ import annotations

import numpy as np

from hiball_graph.calibration.problem import CampaignData
from hiball_graph.ceiling import CeilingLayout
from hiball_graph.validation import Sightings, pose_errors, solve_poses

SMALL = CeilingLayout(n_rows=14, strips_per_row=4)


def campaign_data(sim, head=None) -> CampaignData:
    head = sim.head_model if head is None else head
    return CampaignData(
        head=head,
        layout=sim.options.layout,
        nominal_leds=sim.nominal_leds,
        pose_ids=np.arange(len(sim.true_t)),
        initial_R=sim.initial_R,
        initial_t=sim.initial_t,
        bar_position=sim.pose_bar_position,
        station=sim.pose_station,
        orientation_deg=sim.pose_orientation_deg,
        bar_lengths={(a, b): length for a, b, length in sim.bar_lengths},
        pose_index=sim.sighting_pose,
        led_id=sim.sighting_led,
        view=sim.sighting_view,
        uv=head.ideal_from_measured(sim.sighting_view, sim.uv),
        sigma=sim.sem,
    )


def validation_errors(val, head, leds, sigma=None, k=None) -> tuple[float, float]:
    """(RMS, max) position error (m) of the validation set ``val`` solved on a map."""
    s = Sightings(val.sighting_pose, val.sighting_led, val.sighting_view, val.uv, val.sem)
    sol = solve_poses(head, s, np.arange(len(leds)), leds, map_sigma=sigma, map_k=k)
    ok = sol.converged
    ids = sol.pose_ids[ok]
    pe = pose_errors(sol.R[ok], sol.t[ok], val.true_R[ids], val.true_t[ids])
    n = np.linalg.norm(pe.position_m, axis=1)
    return float(np.sqrt(np.mean(n**2))), float(n.max())
