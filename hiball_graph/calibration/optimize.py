"""One solve of the calibration graph: Dog-Leg or Levenberg-Marquardt, iterated by hand to record
the cost of every iteration (thesis §4.1.1).

GTSAM's cost is ½ Σ ‖whitened residual‖² (robust ρ where a kernel is on). Two failures are
turned into typed exceptions, never a traceback:

- ``Indeterminate``: GTSAM's linear solver found the system indeterminate and named a variable
  (``keys.key_in_message``); the exception carries the key and the values of the last accepted
  iteration, so that the caller (``solve``) can remove the sightings that made it so and retry.
- ``CalibrationFailed``: a non-finite cost (at the start or after an iteration), or any other
  solver error; the message is the reason a report states.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import gtsam

from hiball_graph import keys
from hiball_graph.calibration.result import CalibrationOptions, IterationRecord, Progress

__all__ = [
    "CalibrationFailed",
    "Indeterminate",
    "PassResult",
    "iterate",
    "make_optimizer",
]


class CalibrationFailed(RuntimeError):
    """The solve cannot go on; ``str(exc)`` is the reason, ``history`` the costs so far."""

    def __init__(self, reason: str, history: tuple[IterationRecord, ...] = ()) -> None:
        super().__init__(reason)
        self.reason = reason
        self.history = tuple(history)


class Indeterminate(RuntimeError):
    """GTSAM found the linear system indeterminate near ``key``; ``values`` are the last
    accepted values of the pass and ``records`` its costs so far."""

    def __init__(self, key: int, values: gtsam.Values, records: tuple[IterationRecord, ...]):
        super().__init__(f"indeterminate system near {keys.describe(key)}")
        self.key = key
        self.values = values
        self.records = tuple(records)


@dataclass(frozen=True)
class PassResult:
    """The values at the end of one solve pass, its cost per iteration and why it stopped."""

    values: gtsam.Values
    records: tuple[IterationRecord, ...]
    termination: str

    @property
    def converged(self) -> bool:
        return self.termination.startswith("converged")


# variables every sighting factor may share (the head's, the LED coefficients): ordered last
_BORDER_KINDS = ("lens_centre", "sensor_rotation", "view_calibration", "led_coefficient")


def _border_keys(graph: gtsam.NonlinearFactorGraph) -> list[int]:
    return [k for k in graph.keyVector() if keys.parse(k)[0] in _BORDER_KINDS]


def make_optimizer(
    graph, values, options: CalibrationOptions, relative_tolerance: float, max_iterations: int
):
    """GTSAM's Dog-Leg (Δ0 = ``delta_initial``) or Levenberg-Marquardt optimizer. Variables
    shared by every sighting (a refined head, non-point coefficients) are eliminated last
    (constrained COLAMD): a dense border instead of fill-in everywhere."""
    if options.optimizer == "dogleg":
        params = gtsam.DoglegParams()
        params.setDeltaInitial(options.delta_initial)
    else:
        params = gtsam.LevenbergMarquardtParams()
    border = _border_keys(graph)
    if border:
        params.setOrdering(
            gtsam.Ordering.ColamdConstrainedLastNonlinearFactorGraph(graph, gtsam.KeyVector(border))
        )
    params.setRelativeErrorTol(relative_tolerance)
    params.setAbsoluteErrorTol(options.absolute_tolerance)
    params.setMaxIterations(max_iterations)
    if options.optimizer == "dogleg":
        return gtsam.DoglegOptimizer(graph, values, params)
    return gtsam.LevenbergMarquardtOptimizer(graph, values, params)


def _solver_error(exc: RuntimeError, values, records) -> Exception:
    """``Indeterminate`` when GTSAM names one of our variables, else ``CalibrationFailed``."""
    key = keys.key_in_message(str(exc))
    if key is not None:
        try:
            keys.parse(key)
        except ValueError:
            key = None
    if key is None:
        return CalibrationFailed(f"the solver failed: {' '.join(str(exc).split())}", records)
    return Indeterminate(key, values, records)


def iterate(
    graph,
    values,
    options: CalibrationOptions,
    solve_pass: int,
    t0: float,
    progress: Progress | None,
    relative_tolerance: float | None = None,
    max_iterations: int | None = None,
) -> PassResult:
    """Run the optimizer one iteration at a time (elapsed times from ``t0``) until the cost's
    relative decrease is below ``relative_tolerance`` (default ``options.relative_tolerance``),
    at most ``max_iterations`` (default ``options.max_iterations``) times. Raises
    ``Indeterminate`` or ``CalibrationFailed`` (module docstring)."""
    rel_tol = options.relative_tolerance if relative_tolerance is None else relative_tolerance
    max_it = options.max_iterations if max_iterations is None else max_iterations
    err = graph.error(values)
    records = [IterationRecord(solve_pass, 0, err, time.perf_counter() - t0)]
    if not math.isfinite(err):
        raise CalibrationFailed(
            f"non-finite cost ({err}) at the start of solve pass {solve_pass}", tuple(records)
        )
    try:
        opt = make_optimizer(graph, values, options, rel_tol, max_it)
    except RuntimeError as exc:
        raise _solver_error(exc, values, records) from None
    if progress:
        progress(f"solve {solve_pass}", 0, err)
    termination = f"maximum iterations ({max_it})"
    for it in range(1, max_it + 1):
        try:
            opt.iterate()
        except RuntimeError as exc:  # the optimizer still holds the last accepted values
            raise _solver_error(exc, gtsam.Values(opt.values()), records) from None
        new = opt.error()
        records.append(IterationRecord(solve_pass, it, new, time.perf_counter() - t0))
        if not math.isfinite(new):
            raise CalibrationFailed(
                f"non-finite cost ({new}) at solve pass {solve_pass}, iteration {it}",
                tuple(records),
            )
        if progress:
            progress(f"solve {solve_pass}", it, new)
        if new > err * (1 + 1e-12):
            termination = "cost increased: stopped"
            break
        if gtsam.checkConvergence(rel_tol, options.absolute_tolerance, 0.0, err, new):
            termination = "converged (relative or absolute cost decrease below tolerance)"
            err = new
            break
        err = new
    return PassResult(opt.values(), tuple(records), termination)
