"""One solve of the calibration graph: Dog-Leg or Levenberg-Marquardt, iterated by hand to record
the cost of every iteration, with recovery from indeterminate systems (thesis §4.1.1).

GTSAM's cost is ½ Σ ‖whitened residual‖². An indeterminate system arrives as a ``RuntimeError``
naming the symbol (``keys.key_in_message``): that variable gets a prior (an LED at its nominal
position, a pose at its initial guess, a bar translation where it is) and the solve is retried;
the LED is flagged. The added priors are kept in ``Recovery.extra`` for the later passes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import gtsam

from hiball_graph import keys
from hiball_graph.calibration.graph import to_pose3
from hiball_graph.calibration.problem import CampaignData
from hiball_graph.calibration.result import CalibrationOptions, IterationRecord, Progress
from hiball_graph.factors.priors import LED_PRIOR_SIGMA_M, led_prior, pose_prior

__all__ = ["PassResult", "Recovery", "iterate", "make_optimizer", "solve_pass"]


@dataclass(frozen=True)
class PassResult:
    """The values at the end of one solve pass, its cost per iteration and why it stopped."""

    values: gtsam.Values
    records: tuple[IterationRecord, ...]
    termination: str

    @property
    def converged(self) -> bool:
        return self.termination.startswith("converged")


@dataclass
class Recovery:
    """Priors added to indeterminate variables (kept for later passes) and the LEDs flagged."""

    extra: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    flags: dict[int, str] = field(default_factory=dict)

    def factors_for(self, seen: set[int]) -> gtsam.NonlinearFactorGraph:
        """The added priors whose LED variables (if any) are among ``seen``."""
        g = gtsam.NonlinearFactorGraph()
        for f in range(self.extra.size()):
            factor = self.extra.at(f)
            if all(_led_ok(k, seen) for k in factor.keys()):
                g.add(factor)
        return g


def _led_ok(key: int, seen: set[int]) -> bool:
    kind, idx = keys.parse(key)
    return kind != "led" or idx in seen


def make_optimizer(graph, values, options: CalibrationOptions):
    """GTSAM's Dog-Leg (Δ0 = ``delta_initial``) or Levenberg-Marquardt optimizer."""
    if options.optimizer == "dogleg":
        params = gtsam.DoglegParams()
        params.setDeltaInitial(options.delta_initial)
    else:
        params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(options.relative_tolerance)
    params.setAbsoluteErrorTol(options.absolute_tolerance)
    params.setMaxIterations(options.max_iterations)
    if options.optimizer == "dogleg":
        return gtsam.DoglegOptimizer(graph, values, params)
    return gtsam.LevenbergMarquardtOptimizer(graph, values, params)


def iterate(
    graph,
    values,
    options: CalibrationOptions,
    solve_pass: int,
    t0: float,
    progress: Progress | None,
) -> PassResult:
    """Run the optimizer one iteration at a time (elapsed times from ``t0``)."""
    opt = make_optimizer(graph, values, options)
    err = graph.error(values)
    records = [IterationRecord(solve_pass, 0, err, time.perf_counter() - t0)]
    if progress:
        progress(f"solve {solve_pass}", 0, err)
    termination = f"maximum iterations ({options.max_iterations})"
    for it in range(1, options.max_iterations + 1):
        opt.iterate()
        new = opt.error()
        records.append(IterationRecord(solve_pass, it, new, time.perf_counter() - t0))
        if progress:
            progress(f"solve {solve_pass}", it, new)
        if new > err * (1 + 1e-12):
            termination = "cost increased: stopped"
            break
        if gtsam.checkConvergence(
            options.relative_tolerance, options.absolute_tolerance, 0.0, err, new
        ):
            termination = "converged (relative or absolute cost decrease below tolerance)"
            err = new
            break
        err = new
    return PassResult(opt.values(), tuple(records), termination)


def _recovery_prior(key: int, data: CampaignData, values, options: CalibrationOptions, recovery):
    """The prior(s) that hold an indeterminate variable; None if the key is not ours."""
    kind, index = keys.parse(key)
    if kind == "led":
        sigma = min(options.led_prior_sigma_m, LED_PRIOR_SIGMA_M)
        recovery.flags[index] = "indeterminate: held by an added prior at the nominal position"
        return [led_prior(key, data.nominal_leds[index], sigma)]
    if kind == "pose":
        return pose_prior(
            key,
            to_pose3(data.initial_R[index], data.initial_t[index]),
            options.pose_prior_sigma_rot_rad / 10,
            options.pose_prior_sigma_trans_m / 10,
        )
    if kind == "bar":
        return [
            gtsam.PriorFactorPoint3(
                key, values.atPoint3(key), gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)
            )
        ]
    return None


def solve_pass(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    data: CampaignData,
    options: CalibrationOptions,
    solve_pass: int,
    t0: float,
    progress: Progress | None,
    recovery: Recovery,
) -> PassResult:
    """``iterate``, adding a prior to whatever variable GTSAM reports as indeterminate (to
    ``graph`` and ``recovery``) and retrying, at most ``max_indeterminate_retries`` times."""
    for _ in range(options.max_indeterminate_retries + 1):
        try:
            return iterate(graph, values, options, solve_pass, t0, progress)
        except RuntimeError as exc:
            key = keys.key_in_message(str(exc))
            if key is None:
                raise
            try:
                priors = _recovery_prior(key, data, values, options, recovery)
            except ValueError:  # a symbol that is not one of ours
                priors = None
            if priors is None:
                raise
            for f in priors:
                graph.add(f)
                recovery.extra.add(f)
            if progress:
                progress(f"indeterminate {keys.describe(key)}: prior added, retrying", 0, 0.0)
    raise RuntimeError("calibration: too many indeterminate variables (see the flagged LEDs)")
