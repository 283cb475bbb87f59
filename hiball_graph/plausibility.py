"""Plausibility of the inputs, checked before any solve: what a metrologist looks at first.

Well-formed data can still be absurd: a pose guess a kilometre away, bar lengths in the wrong
unit, a standard error of 1e-300, a head with negative focal lengths, a tracking stream whose
time stamps repeat. The loader cannot see these (each value is legal on its own); the functions
here can. Each is pure, takes arrays and the name of the file they came from, and returns a list
of ``Finding`` (file, 1-based line, field, value, severity):

- ``refuse``: the data cannot give a trustworthy answer; the command stops before solving, with
  a one-line message naming the file, line, field and value (exit 2);
- ``warn``: the data can still be used but deserves a look; the command prints it on stderr
  and lists it in its report.

The bounds are stated as module constants and in docs/system.md. Frames and units: the ceiling
frame W, metres, radians, seconds, normalized sensor units (u, v in [-1, 1]).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

REFUSE = "refuse"
WARN = "warn"

SIGMA_MIN = 1e-7
"""Smallest standard error accepted (normalized units): one reading's σ is ~1.5e-3 and a mean of
100 readings ~1.5e-4; below 1e-7 (about 0.006 µrad) it is not a physical LEPD."""
SIGMA_MAX = 1e-1
"""Largest standard error accepted (normalized units): 5 % of the sensor's width."""
ROOM_MARGIN_M = 2.0
"""A pose guess may lie this far outside the nominal map's extent in x and y."""
ROOM_DEPTH_M = 6.0
"""A pose guess may hang this far below the lowest LED (and not above the highest)."""
POSE_RESIDUAL_WARN_RAD = 0.02
"""Median angle between a pose guess's predicted and measured sightings that earns a warning."""
POSE_RESIDUAL_REFUSE_RAD = 0.1
"""... and a refusal: 0.1 rad is the whole field of a view (each view sees < 6 deg)."""
BAR_TOLERANCE = 0.05
"""Relative tolerance of a bar length against the distance of the pose guesses it joins."""
BAR_LENGTH_RANGE_M = (0.01, 10.0)
"""Physical range of a bar length (station spacing 0.25 m by default)."""
MIN_BAR_POSITIONS = 2
"""Bar positions needed for the scale: one position fixes it along one line only."""
MAP_MAX_M = 1000.0
"""Largest LED coordinate accepted, m (a room, not a planet)."""
MAP_SIGMA_MAX_M = 1.0
"""Largest LED 1-sigma accepted in a ceiling map, m."""
TIME_RESOLUTION_S = 1e-6
"""Two sightings closer than this in time share a time stamp."""
TIME_GAP_WARN_S = 1.0
"""A gap in a tracking stream longer than this earns a warning (the tracker restarts)."""
MIN_TRACKING_SIGHTINGS = 30
"""Sightings a tracker needs to start (one initialization burst)."""
FOCAL_RANGE = (1.0, 1000.0)
"""Range of a view's focal lengths in normalized units (nominal 12-16)."""
PRINCIPAL_POINT_MAX = 100.0
"""Largest |u0|, |v0| accepted (secondary views sit far off the sensor: up to ~7.4 nominal)."""
FY_FX_RANGE = (0.5, 2.0)
"""Range of fy / fx of a view."""
LENS_CENTRE_MAX_M = 0.5
"""Largest distance of a lens centre from the head origin (the head is ~5 cm across)."""
LED_DISTANCE_RANGE_M = (0.05, 100.0)
"""Range of a goniometer LED distance."""


@dataclass(frozen=True)
class Finding:
    """One plausibility finding. ``line`` is the 1-based line in ``file`` (the header is line 1)
    of the first row concerned, ``count`` the number of rows with the same problem."""

    severity: str
    file: str
    line: int | None
    field: str | None
    value: object
    message: str
    count: int = 1
    count_of: str = "rows"

    def __post_init__(self) -> None:
        if self.severity not in (REFUSE, WARN):
            raise ValueError(f"Finding.severity: {self.severity!r} is not {REFUSE!r} or {WARN!r}")

    def __str__(self) -> str:
        where = str(self.file)
        if self.line is not None:
            where += f", line {self.line}"
        if self.field is not None:
            where += f", field '{self.field}'"
        value = "" if self.value is None else f"{_fmt(self.value)}: "
        more = f" ({self.count} {self.count_of})" if self.count > 1 else ""
        return f"{where}: {value}{self.message}{more}"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["value"] = _fmt(self.value) if self.value is not None else None
        d["text"] = str(self)
        return d


class PlausibilityError(ValueError):
    """Input refused as implausible; the message is the first refusal (one line)."""

    def __init__(self, findings: Sequence[Finding]) -> None:
        self.findings = tuple(findings)
        refused = [f for f in self.findings if f.severity == REFUSE]
        text = str(refused[0]) if refused else "implausible input"
        if len(refused) > 1:
            text += f" (and {len(refused) - 1} more refusal{'s' if len(refused) > 2 else ''})"
        super().__init__(text)


def _fmt(x: object) -> str:
    if isinstance(x, float | np.floating):
        return f"{float(x):.6g}"
    if isinstance(x, np.integer):
        return str(int(x))
    return str(x)


def refuse_or_warnings(findings: Iterable[Finding]) -> list[Finding]:
    """Raise ``PlausibilityError`` if any finding refuses; else return the warnings."""
    findings = list(findings)
    if any(f.severity == REFUSE for f in findings):
        raise PlausibilityError(findings)
    return [f for f in findings if f.severity == WARN]


def _rows(mask: np.ndarray) -> tuple[int, int]:
    """(index of the first True, count)."""
    idx = np.flatnonzero(mask)
    return int(idx[0]), len(idx)


def _first_bad(
    bad: np.ndarray,
    severity: str,
    file: str | Callable[[int], str],
    first_line: int | None,
    field: str | None,
    values: np.ndarray | None,
    message: str | Callable[[int], str],
    count_of: str = "rows",
) -> list[Finding]:
    """[] when no entry of ``bad`` is True; else one finding for the first bad row i (line
    ``first_line + i``, value ``values[i]``) that counts them all. ``file`` and ``message``
    may be functions of i."""
    if not bad.any():
        return []
    i, n = _rows(bad)
    return [
        Finding(
            severity,
            file(i) if callable(file) else file,
            None if first_line is None else i + first_line,
            field,
            None if values is None else values[i],
            message(i) if callable(message) else message,
            n,
            count_of,
        )
    ]


# -- measurements --------------------------------------------------------------------------------


def check_sigmas(
    sigma: np.ndarray,
    file: str,
    fields: Sequence[str],
    *,
    first_line: int = 2,
    lo: float = SIGMA_MIN,
    hi: float = SIGMA_MAX,
) -> list[Finding]:
    """Standard errors (N,) or (N, k) (normalized units, one column per field) inside [lo, hi]."""
    s = np.asarray(sigma, dtype=float).reshape(len(sigma), -1)
    out = []
    for k, name in enumerate(fields):
        col = s[:, k]
        out += _first_bad(
            ~((col >= lo) & (col <= hi)),
            REFUSE,
            file,
            first_line,
            name,
            col,
            f"a standard error outside the physical range [{lo:g}, {hi:g}] (normalized units)",
        )
    return out


def check_count(n: int, minimum: int, file: str, what: str) -> list[Finding]:
    """At least ``minimum`` rows of ``what``."""
    if n >= minimum:
        return []
    return [
        Finding(REFUSE, file, None, None, None, f"only {n} {what}: at least {minimum} are needed")
    ]


def check_timestamps(
    t: np.ndarray, file: str, field: str = "t", *, first_line: int = 2
) -> list[Finding]:
    """A tracking stream's time stamps (s): strictly increasing by more than
    ``TIME_RESOLUTION_S`` (repeats are warned, a stream without two distinct times is refused,
    a backward step is refused), gaps over ``TIME_GAP_WARN_S`` warned."""
    t = np.asarray(t, dtype=float)
    if len(t) < 2:
        return []
    out = []
    dt = np.diff(t)
    later = t[1:]
    out += _first_bad(
        dt < -TIME_RESOLUTION_S, REFUSE, file, first_line + 1, field, later, "time goes backwards"
    )
    if not t[-1] - t[0] > TIME_RESOLUTION_S:
        out.append(
            Finding(
                REFUSE,
                file,
                first_line,
                field,
                t[0],
                f"all {len(t)} sightings share one time stamp: a stream needs time to pass",
            )
        )
        return out
    same = np.abs(dt) <= TIME_RESOLUTION_S
    out += _first_bad(
        same,
        REFUSE if np.count_nonzero(same) > len(t) // 2 else WARN,
        file,
        first_line + 1,
        field,
        later,
        f"the same time stamp as the previous sighting (within {TIME_RESOLUTION_S:g} s): "
        "a tracker needs strictly increasing times",
    )
    out += _first_bad(
        dt > TIME_GAP_WARN_S,
        WARN,
        file,
        first_line + 1,
        field,
        later,
        lambda i: (
            f"a gap of {dt[i]:.3g} s after the previous sighting "
            f"(over {TIME_GAP_WARN_S:g} s: the tracker starts again)"
        ),
    )
    return out


def check_led_distances(distance_m: np.ndarray, file: str, field: str) -> list[Finding]:
    """Goniometer LED distances (m) inside ``LED_DISTANCE_RANGE_M``."""
    d = np.asarray(distance_m, dtype=float)
    lo, hi = LED_DISTANCE_RANGE_M
    return _first_bad(
        ~((d >= lo) & (d <= hi)),
        REFUSE,
        file,
        2,
        field,
        d,
        f"an LED distance outside [{lo:g}, {hi:g}] m",
    )


def check_view_counts(view: np.ndarray, file: str, *, minimum: int = 6) -> list[Finding]:
    """Goniometer readings per view: a view with fewer than ``minimum`` (the DLT's 6) keeps its
    starting model (warned); no view with enough is refused."""
    from hiball_graph.head import N_VIEWS

    counts = np.bincount(np.asarray(view, dtype=np.int64), minlength=N_VIEWS)
    few = counts < minimum
    if few.all():
        return [
            Finding(
                REFUSE,
                file,
                None,
                "view",
                int(counts.max()),
                f"readings at most per view: a view needs at least {minimum}",
            )
        ]
    if few.any():
        v = int(np.flatnonzero(few)[0])
        return [
            Finding(
                WARN,
                file,
                None,
                "view",
                v,
                f"view with {int(counts[v])} readings (< {minimum}): it keeps the starting model",
                int(few.sum()),
                "views",
            )
        ]
    return []


# -- maps and the head ---------------------------------------------------------------------------


def check_map(
    xyz: np.ndarray, sigma: np.ndarray | None, file: str, *, first_line: int = 2
) -> list[Finding]:
    """A ceiling map (n, 3) m, with optional 1-sigma (n, 3) m: coordinates within
    ``MAP_MAX_M``, sigmas within ``MAP_SIGMA_MAX_M``, at least 3 LEDs not on one line."""
    xyz = np.asarray(xyz, dtype=float).reshape(-1, 3)
    out = []
    for k, a in enumerate("xyz"):
        c = xyz[:, k]
        out += _first_bad(
            ~(np.abs(c) <= MAP_MAX_M),
            REFUSE,
            file,
            first_line,
            a,
            c,
            f"an LED coordinate beyond {MAP_MAX_M:g} m: not a room",
        )
    if sigma is not None:
        sigma = np.asarray(sigma, dtype=float).reshape(-1, 3)
        for k, a in enumerate("xyz"):
            c = sigma[:, k]
            out += _first_bad(
                ~(c <= MAP_SIGMA_MAX_M),
                REFUSE,
                file,
                first_line,
                f"s{a}",
                c,
                f"an LED 1-sigma over {MAP_SIGMA_MAX_M:g} m",
            )
    if not out:
        centred = xyz - xyz.mean(axis=0) if len(xyz) else xyz
        sv = np.linalg.svd(centred, compute_uv=False) if len(xyz) >= 3 else np.zeros(1)
        if len(xyz) < 3 or sv[1] <= 1e-9 * max(sv[0], 1e-300):
            out.append(
                Finding(REFUSE, file, None, None, None, "fewer than 3 LEDs off one line: not a map")
            )
    return out


def check_head(model, source: str) -> list[Finding]:
    """A head model is a valid camera for every view: focal lengths in ``FOCAL_RANGE`` (so
    positive), aspect ratio in ``FY_FX_RANGE``, principal point within ``PRINCIPAL_POINT_MAX``,
    lens centres within ``LENS_CENTRE_MAX_M`` of the origin, finite view rotations."""

    def in_views(i: int) -> str:
        return f"{source}: views[{i}]"

    out = []
    lo, hi = FOCAL_RANGE
    for name, field in (("fx", "alpha"), ("fy", "beta")):
        v = np.asarray(getattr(model, name), dtype=float)
        out += _first_bad(
            ~((v >= lo) & (v <= hi)),
            REFUSE,
            in_views,
            None,
            field,
            v,
            f"focal length {name} outside [{lo:g}, {hi:g}] (normalized units): not a camera",
            "views",
        )
    if not out:
        aspect = np.asarray(model.fy, float) / np.asarray(model.fx, float)
        a_lo, a_hi = FY_FX_RANGE
        out += _first_bad(
            ~((aspect >= a_lo) & (aspect <= a_hi)),
            REFUSE,
            in_views,
            None,
            "beta",
            aspect,
            f"aspect ratio fy/fx outside [{a_lo:g}, {a_hi:g}]",
            "views",
        )
    for name in ("u0", "v0"):
        v = np.asarray(getattr(model, name), dtype=float)
        out += _first_bad(
            ~(np.abs(v) <= PRINCIPAL_POINT_MAX),
            REFUSE,
            in_views,
            None,
            name,
            v,
            f"principal point beyond {PRINCIPAL_POINT_MAX:g} (normalized units)",
            "views",
        )
    c = np.linalg.norm(np.asarray(model.lens_centres, dtype=float), axis=1)
    out += _first_bad(
        ~(c <= LENS_CENTRE_MAX_M),
        REFUSE,
        lambda i: f"{source}: lenses[{i}]",
        None,
        "centre_m",
        c,
        lambda i: f"a lens centre {c[i]:.3g} m from the head origin (over {LENS_CENTRE_MAX_M:g} m)",
        "lenses",
    )
    R = np.asarray(model.view_rotations, dtype=float)
    err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).reshape(len(R), -1).max(axis=1)
    out += _first_bad(
        ~(err <= 1e-6) | ~(np.linalg.det(R) > 0),
        REFUSE,
        in_views,
        None,
        "camera_from_head_wxyz",
        None,
        "the view's rotation is not a proper rotation",
        "views",
    )
    return out


# -- static campaigns ----------------------------------------------------------------------------


def check_poses_in_room(
    t: np.ndarray, leds_xyz: np.ndarray, file: str, *, first_line: int = 2
) -> list[Finding]:
    """Pose guesses t (P, 3) m inside the room of the nominal map leds_xyz (n, 3): within
    ``ROOM_MARGIN_M`` of the map's x, y extent, below its highest LED and at most
    ``ROOM_DEPTH_M`` below its lowest."""
    t = np.asarray(t, dtype=float).reshape(-1, 3)
    leds = np.asarray(leds_xyz, dtype=float).reshape(-1, 3)
    lo, hi = leds.min(axis=0), leds.max(axis=0)
    out = []
    for k, a in enumerate("xy"):
        out += _first_bad(
            ~((t[:, k] >= lo[k] - ROOM_MARGIN_M) & (t[:, k] <= hi[k] + ROOM_MARGIN_M)),
            REFUSE,
            file,
            first_line,
            a,
            t[:, k],
            f"the pose guess is outside the room: the nominal map spans "
            f"[{lo[k]:.3g}, {hi[k]:.3g}] m (margin {ROOM_MARGIN_M:g} m)",
        )
    out += _first_bad(
        ~((t[:, 2] <= hi[2]) & (t[:, 2] >= lo[2] - ROOM_DEPTH_M)),
        REFUSE,
        file,
        first_line,
        "z",
        t[:, 2],
        f"the pose guess is not below the ceiling: LEDs at z in [{lo[2]:.3g}, "
        f"{hi[2]:.3g}] m, the head hangs at most {ROOM_DEPTH_M:g} m below",
    )
    return out


def check_pose_sightings(
    model,
    R: np.ndarray,
    t: np.ndarray,
    pose_index: np.ndarray,
    view: np.ndarray,
    uv: np.ndarray,
    sigma: np.ndarray,
    leds_xyz: np.ndarray,
    pose_file: str,
    *,
    first_line: int = 2,
) -> list[Finding]:
    """Each pose guess (R (P,3,3), t (P,3), world_from_head) explains its own sightings: the
    median angle between the predicted (through ``model`` on ``leds_xyz`` (N, 3), one row per
    sighting) and measured ``uv`` (N, 2) is below ``POSE_RESIDUAL_REFUSE_RAD`` (warning above
    ``POSE_RESIDUAL_WARN_RAD``), most LEDs lie in front of the view, and the initial cost with
    the sightings' ``sigma`` (N, 2) is finite."""
    from hiball_graph.head import project

    P = len(t)
    if len(view) == 0 or P == 0:
        return []
    pose_index = np.asarray(pose_index, dtype=np.int64)
    with np.errstate(all="ignore"):
        pr = project(model, view, R[pose_index], t[pose_index], leds_xyz)
        r = np.linalg.norm(pr.uv - uv, axis=1)
        ang = r / np.asarray(model.fx, float)[view]
        ang = np.where((pr.depth > 0) & np.isfinite(ang), ang, np.inf)
    order = np.argsort(pose_index, kind="stable")
    bounds = np.searchsorted(pose_index[order], np.arange(P + 1))
    med = np.full(P, np.nan)
    behind = np.zeros(P)
    for i in range(P):
        a = ang[order[bounds[i] : bounds[i + 1]]]
        if len(a):
            med[i] = np.median(a)
            behind[i] = np.mean(~np.isfinite(a))
    seen = np.isfinite(med) | (behind > 0)

    def refused(i: int) -> str:
        what = (
            "most of its LEDs are behind the views"
            if behind[i] > 0.5
            else f"median angle {med[i]:.3g} rad between predicted and measured sightings"
        )
        return (
            f"the pose guess (x, y, z, qw..qz) does not explain its own sightings ({what}; "
            f"limit {POSE_RESIDUAL_REFUSE_RAD:g} rad)"
        )

    out = _first_bad(
        seen & ((behind > 0.5) | ~(med <= POSE_RESIDUAL_REFUSE_RAD)),
        REFUSE,
        pose_file,
        first_line,
        None,
        None,
        refused,
        "poses",
    )
    if out:
        return out
    out += _first_bad(
        seen & (med > POSE_RESIDUAL_WARN_RAD),
        WARN,
        pose_file,
        first_line,
        None,
        None,
        lambda i: (
            f"the pose guess (x, y, z, qw..qz) explains its sightings poorly (median angle "
            f"{med[i]:.3g} rad, over {POSE_RESIDUAL_WARN_RAD:g})"
        ),
        "poses",
    )
    with np.errstate(all="ignore"):
        cost = 0.5 * float(np.sum(((pr.uv - uv) / sigma) ** 2))
    if not math.isfinite(cost):
        out.append(
            Finding(
                REFUSE,
                pose_file,
                None,
                None,
                None,
                "the initial cost of the sightings is not finite (check the sigmas)",
            )
        )
    return out


def check_bar(
    station_a: np.ndarray,
    station_b: np.ndarray,
    length_m: np.ndarray,
    bar_file: str,
    bar_position: np.ndarray,
    station: np.ndarray,
    orientation_deg: np.ndarray,
    t: np.ndarray,
    poses_file: str,
    *,
    min_positions: int = MIN_BAR_POSITIONS,
) -> list[Finding]:
    """The bar: lengths (m) inside ``BAR_LENGTH_RANGE_M`` and within ``BAR_TOLERANCE`` of the
    median distance between the pose guesses t (P, 3) at the two stations (same position and
    orientation); at least ``min_positions`` positions with two stations or more (the scale
    of a calibration needs ``MIN_BAR_POSITIONS``; a validation's bar metric needs one)."""
    out = []
    length_m = np.asarray(length_m, dtype=float)
    lo, hi = BAR_LENGTH_RANGE_M
    out += _first_bad(
        ~((length_m >= lo) & (length_m <= hi)),
        REFUSE,
        bar_file,
        2,
        "length_m",
        length_m,
        f"a bar length outside [{lo:g}, {hi:g}] m",
    )
    on = np.asarray(bar_position) >= 0
    keys = {}
    for i in np.flatnonzero(on):
        keys.setdefault((int(bar_position[i]), int(orientation_deg[i])), {})[int(station[i])] = i
    if not out:
        for k, (a, b, length) in enumerate(zip(station_a, station_b, length_m)):
            d = [
                float(np.linalg.norm(t[s[int(a)]] - t[s[int(b)]]))
                for s in keys.values()
                if int(a) in s and int(b) in s
            ]
            if not d:
                continue
            ref = float(np.median(d))
            if not abs(length - ref) <= BAR_TOLERANCE * ref:
                out.append(
                    Finding(
                        REFUSE,
                        bar_file,
                        k + 2,
                        "length_m",
                        length,
                        f"stations {int(a)}-{int(b)} of the pose guesses are {ref:.4g} m apart "
                        f"(median of {len(d)}): the length is not within "
                        f"{BAR_TOLERANCE:.0%} of it",
                    )
                )
                break
    positions = {p for (p, _o), s in keys.items() if len(s) >= 2}
    if len(positions) < min_positions:
        out.append(
            Finding(
                REFUSE,
                poses_file,
                None,
                "bar_position",
                len(positions),
                f"bar position(s) with two stations: the scale needs at least "
                f"{min_positions} (one position fixes it along one line only; "
                "--bar off calibrates without the bar)"
                if min_positions > 1
                else "bar positions with two stations: the bar metric needs one",
            )
        )
    return out


def campaign_findings(data, *, bar: bool = True) -> list[Finding]:
    """Every check of a static campaign held in a ``calibration.problem.CampaignData`` (read
    duck-typed: head, nominal_leds, initial poses, bar, sightings; ``source`` its directory),
    but the head itself (``check_head``, done where the head is read). ``bar`` False skips the
    bar checks (a calibration without the bar)."""
    src = str(data.source)
    poses, sightings, bar_file = f"{src}/poses.csv", f"{src}/sightings.csv", f"{src}/bar.csv"
    out = check_map(data.nominal_leds, None, f"{src}/nominal_ceiling.csv")
    out += check_sigmas(data.sigma, sightings, ("sigma_u", "sigma_v"))
    out += check_poses_in_room(data.initial_t, data.nominal_leds, poses)
    if not any(f.severity == REFUSE for f in out):
        out += check_pose_sightings(
            data.head,
            data.initial_R,
            data.initial_t,
            data.pose_index,
            data.view,
            data.uv,
            data.sigma,
            data.nominal_leds[data.led_id],
            poses,
        )
    if bar:
        items = list(data.bar_lengths.items())
        a = np.array([k[0] for k, _ in items], dtype=np.int64)
        b = np.array([k[1] for k, _ in items], dtype=np.int64)
        length = np.array([v for _, v in items], dtype=float)
        out += check_bar(
            a,
            b,
            length,
            bar_file,
            data.bar_position,
            data.station,
            data.orientation_deg,
            data.initial_t,
            poses,
        )
    return out
