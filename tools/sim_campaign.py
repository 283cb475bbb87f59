"""An in-memory ``StaticSimulation`` as the ``CampaignData`` the calibration reads (shared by
the benchmarks and the tests; not part of the library, which never sees a simulation)."""

from __future__ import annotations

import numpy as np

from hiball_graph.calibration.problem import CampaignData


def campaign_data(sim, head=None, source: str = "<memory>") -> CampaignData:
    """The campaign as ``hiball calibrate`` reads it from the simulation's files: measured
    (u, v) through ``head``'s correction tables (default the simulation's head) at each LED's
    distance from its pose's initial position, as ``campaign_from_dataset`` does."""
    head = sim.head_model if head is None else head
    dist = np.linalg.norm(
        sim.nominal_leds[sim.sighting_led] - sim.initial_t[sim.sighting_pose], axis=1
    )
    return CampaignData(
        head=head,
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
        uv=head.ideal_from_measured(sim.sighting_view, sim.uv, dist),
        sigma=sim.sem,
        source=source,
    )
