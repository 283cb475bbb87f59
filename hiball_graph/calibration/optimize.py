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
_HEAD_KINDS = ("lens_centre", "sensor_rotation", "view_calibration")
_BORDER_KINDS = (*_HEAD_KINDS, "led_coefficient")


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
    ordering = None
    if border:
        ordering = gtsam.Ordering.ColamdConstrainedLastNonlinearFactorGraph(
            graph, gtsam.KeyVector(border)
        )
        params.setOrdering(ordering)
    params.setRelativeErrorTol(relative_tolerance)
    params.setAbsoluteErrorTol(options.absolute_tolerance)
    params.setMaxIterations(max_iterations)
    if options.optimizer == "dogleg":
        if ordering is not None and any(keys.parse(k)[0] in _HEAD_KINDS for k in border):
            return PythonDogleg(graph, values, ordering, options.delta_initial)
        return gtsam.DoglegOptimizer(graph, values, params)
    return gtsam.LevenbergMarquardtOptimizer(graph, values, params)


class PythonDogleg:
    """Powell's Dog-Leg, one step per iteration, exactly as GTSAM's ``DoglegOptimizer``
    (``DoglegOptimizerImpl::Iterate``, mode ONE_STEP_PER_ITERATION: the same gain ratio, trust
    region updates and step), driven from Python on GTSAM's linearization and multifrontal
    elimination. For graphs of Python factors (``factors.nonpoint``) GTSAM's own optimizer
    spends about twice the CPU of these calls made from Python (thesis scale, refined head:
    5-6.5 s an iteration against 2.5 s; measured, cause not found), so the refined head is
    solved with this one. Same interface as the GTSAM optimizers that ``iterate`` uses."""

    def __init__(self, graph, values, ordering: gtsam.Ordering, delta: float) -> None:
        self._graph = graph
        self._ordering = ordering
        self._values = gtsam.Values(values)
        self._error = graph.error(self._values)
        self._delta = float(delta)

    def values(self) -> gtsam.Values:
        return self._values

    def error(self) -> float:
        return self._error

    @staticmethod
    def _dogleg_point(delta: float, dx_u, dx_n):
        uu, nn = dx_u.squaredNorm(), dx_n.squaredNorm()
        if delta * delta < uu:  # the trust region inside the steepest-descent point
            return dx_u.scale(math.sqrt(delta * delta / uu))
        if delta * delta >= nn:  # the Gauss-Newton point inside it
            return dx_n
        un = dx_u.dot(dx_n)
        a, b, c = uu - 2.0 * un + nn, 2.0 * (un - uu), uu - delta * delta
        root = math.sqrt(b * b - 4.0 * a * c)
        eps = 2.220446049250313e-16
        tau = None
        for cand in ((-b + root) / (2.0 * a), (-b - root) / (2.0 * a)):
            if -eps <= cand <= 1.0 + eps:
                tau = cand
                break
        if tau is None:
            raise RuntimeError("Failed to find tau in the Dog-Leg blend")
        return dx_u.scale(1.0 - tau).add(dx_n.scale(tau))

    def iterate(self) -> None:
        lin = self._graph.linearize(self._values)
        bt = lin.eliminateMultifrontal(self._ordering)
        dx_u = bt.optimizeGradientSearch()
        dx_n = bt.optimize()
        m_error = bt.error(gtsam.VectorValues.Zero(dx_u))
        f_error = self._error
        delta = self._delta
        while True:
            dx_d = self._dogleg_point(delta, dx_u, dx_n)
            x_d = self._values.retract(dx_d)
            new_f = self._graph.error(x_d)
            new_m = bt.error(dx_d)
            if abs(f_error - new_f) < 1e-15 or abs(m_error - new_m) < 1e-15:
                rho = 0.5
            else:
                rho = (f_error - new_f) / (m_error - new_m)
            if rho >= 0.75:
                delta = max(delta, 3.0 * dx_d.norm())
                break
            if rho >= 0.25:
                break
            if rho >= 0.0:
                delta = 0.5 * delta if delta > 1e-5 else delta
                break
            if delta > 1e-5:  # the cost went up (or is not finite): a smaller step
                delta *= 0.5
                continue
            x_d, new_f = self._values, f_error  # no step lowers the cost: stay
            break
        self._values, self._error, self._delta = x_d, new_f, delta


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
