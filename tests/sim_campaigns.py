"""Small simulated campaigns for the tests of the models beyond the thesis (not a test module).

``campaign_data`` (tools/sim_campaign.py, shared with the benchmarks) turns an in-memory
``StaticSimulation`` into the ``CampaignData`` the calibration reads (what
``campaign_from_dataset`` gives from its files), with the head the user has (``head``, default
the simulation's).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from hiball_graph.ceiling import CeilingLayout
from hiball_graph.validation import Sightings, pose_errors, solve_poses

_spec = importlib.util.spec_from_file_location(
    "sim_campaign", Path(__file__).resolve().parents[1] / "tools" / "sim_campaign.py"
)
_mod = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_mod)
campaign_data = _mod.campaign_data  # the benchmarks' conversion (tools/sim_campaign.py)

SMALL = CeilingLayout(n_rows=14, strips_per_row=4)


def validation_errors(val, head, leds, sigma=None, k=None) -> tuple[float, float]:
    """(RMS, max) position error (m) of the validation set ``val`` solved on a map."""
    s = Sightings(val.sighting_pose, val.sighting_led, val.sighting_view, val.uv, val.sem)
    sol = solve_poses(head, s, np.arange(len(leds)), leds, map_sigma=sigma, map_k=k)
    ok = sol.converged
    ids = sol.pose_ids[ok]
    pe = pose_errors(sol.R[ok], sol.t[ok], val.true_R[ids], val.true_t[ids])
    n = np.linalg.norm(pe.position_m, axis=1)
    return float(np.sqrt(np.mean(n**2))), float(n.max())
