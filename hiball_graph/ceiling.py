"""The LED ceiling: layout, serpentine chain addresses, nominal map and ceiling frame (docs/system.md: frames, ceiling).

Layout (thesis §2.2.2): rigid strips of 8 LEDs at 76.2 mm pitch laid end to end along rows; rows
203.2 mm apart; the default is 35 rows x 10 strips = 2,800 LEDs over about 6.1 x 6.9 m. Strips are
chained row by row in a serpentine: row 0 runs toward +x, row 1 back toward -x, and so on. An LED's
id is its chain address (its position in the chain, 0-based), which is how a command reaches it
(position encoding).

Grid indices: ``row`` (0..n_rows-1, along y) and ``col`` (0..leds_per_row-1, along x), so the
nominal position of an LED is (col * pitch, row * row_spacing, 0).

Ceiling frame W (docs/system.md: frames): origin at LED 0 (first LED of the chain), x along the first row, y along
the first column (LEDs with col = 0), z = x cross y. Directions are least-squares line fits through
those LEDs, so the frame is defined for any map, planar or not. With the default layout z points up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PITCH_M = 0.0762  # 3 in, LED spacing along a strip
ROW_SPACING_M = 0.2032  # 8 in, between rows
LEDS_PER_STRIP = 8
EMISSION_HALF_ANGLE_RAD = np.radians(65.0)  # 130 deg emission cone
INSTALL_TOLERANCE_M = 0.0127  # 1/2 in between installed and nominal positions


@dataclass(frozen=True)
class CeilingLayout:
    """Geometry of the LED grid and its serpentine chain."""

    n_rows: int = 35
    strips_per_row: int = 10
    leds_per_strip: int = LEDS_PER_STRIP
    pitch_m: float = PITCH_M
    row_spacing_m: float = ROW_SPACING_M

    def __post_init__(self) -> None:
        for name in ("n_rows", "strips_per_row", "leds_per_strip"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"CeilingLayout.{name} must be >= 1")
        if self.pitch_m <= 0 or self.row_spacing_m <= 0:
            raise ValueError("CeilingLayout: pitch and row spacing must be > 0")
        if self.n_rows < 2 or self.leds_per_row < 2:
            raise ValueError("CeilingLayout: need at least 2 rows and 2 LEDs per row for a frame")

    @property
    def leds_per_row(self) -> int:
        return self.strips_per_row * self.leds_per_strip

    @property
    def n_leds(self) -> int:
        return self.n_rows * self.leds_per_row

    @property
    def n_strips(self) -> int:
        return self.n_rows * self.strips_per_row

    def row_col(self, led_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grid (row, col) of chain addresses."""
        led_ids = np.asarray(led_ids, dtype=np.int64)
        row, i = np.divmod(led_ids, self.leds_per_row)
        col = np.where(row % 2 == 0, i, self.leds_per_row - 1 - i)
        return row, col

    def led_id(self, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """Chain address of grid cells (row, col)."""
        row = np.asarray(row, dtype=np.int64)
        col = np.asarray(col, dtype=np.int64)
        i = np.where(row % 2 == 0, col, self.leds_per_row - 1 - col)
        return row * self.leds_per_row + i

    def strip_of(self, led_ids: np.ndarray) -> np.ndarray:
        """Strip index (in chain order) of each LED."""
        return np.asarray(led_ids, dtype=np.int64) // self.leds_per_strip

    def extent_m(self) -> tuple[float, float]:
        """Nominal (x, y) extent of the LED grid, m."""
        return (self.leds_per_row - 1) * self.pitch_m, (self.n_rows - 1) * self.row_spacing_m

    def to_dict(self) -> dict:
        return {
            "n_rows": self.n_rows,
            "strips_per_row": self.strips_per_row,
            "leds_per_strip": self.leds_per_strip,
            "pitch_m": self.pitch_m,
            "row_spacing_m": self.row_spacing_m,
        }

    @classmethod
    def from_dict(cls, data: dict) -> CeilingLayout:
        return cls(
            int(data["n_rows"]),
            int(data["strips_per_row"]),
            int(data["leds_per_strip"]),
            float(data["pitch_m"]),
            float(data["row_spacing_m"]),
        )


def nominal_map(layout: CeilingLayout) -> np.ndarray:
    """Nominal LED positions (n_leds, 3) in W, m, indexed by chain address."""
    row, col = layout.row_col(np.arange(layout.n_leds))
    return np.stack(
        [col * layout.pitch_m, row * layout.row_spacing_m, np.zeros(layout.n_leds)], axis=1
    )


def _line_direction(points: np.ndarray, toward: np.ndarray) -> np.ndarray:
    centred = points - points.mean(axis=0)
    d = np.linalg.svd(centred, full_matrices=False)[2][0]
    return d if d @ toward >= 0 else -d


def ceiling_frame(positions: np.ndarray, layout: CeilingLayout) -> tuple[np.ndarray, np.ndarray]:
    """(R, o) of the ceiling frame of a map given in any frame F: p_W = R^T (p_F - o).

    R's columns are the W axes expressed in F; o is LED 0's position in F.
    """
    positions = np.asarray(positions, dtype=float)
    if positions.shape != (layout.n_leds, 3):
        raise ValueError(f"map has shape {positions.shape}, layout needs ({layout.n_leds}, 3)")
    ids = np.arange(layout.n_leds)
    row, col = layout.row_col(ids)
    first_row = positions[ids[row == 0][np.argsort(col[row == 0])]]
    first_col = positions[ids[col == 0][np.argsort(row[col == 0])]]
    x = _line_direction(first_row, first_row[-1] - first_row[0])
    y = _line_direction(first_col, first_col[-1] - first_col[0])
    y = y - (y @ x) * x
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=1), positions[0].copy()


def express_in_ceiling_frame(positions: np.ndarray, layout: CeilingLayout) -> np.ndarray:
    """The same map expressed in its own ceiling frame (LED 0 at the origin, docs/system.md: frames)."""
    R, o = ceiling_frame(positions, layout)
    return (np.asarray(positions, dtype=float) - o) @ R


def nominal_fit_frame(positions: np.ndarray, nominal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of the nominal-fit frame of a map given in any frame F: p_W = R p_F + t is the
    rigid motion that best fits the map onto the nominal map (least squares over every LED,
    equal weights; Kabsch without scale). Both arrays (n_leds, 3), indexed by chain address."""
    a = np.asarray(positions, dtype=float)
    b = np.asarray(nominal, dtype=float)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3 or len(a) < 3:
        raise ValueError(f"map {a.shape} and nominal map {b.shape}: expected the same (n, 3)")
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    U, _, Vt = np.linalg.svd((b - cb).T @ (a - ca))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    return R, cb - R @ ca


def express_in_nominal_fit_frame(positions: np.ndarray, nominal: np.ndarray) -> np.ndarray:
    """The same map expressed in its nominal-fit frame (``nominal_fit_frame``)."""
    R, t = nominal_fit_frame(positions, nominal)
    return np.asarray(positions, dtype=float) @ R.T + t


def led_normals(n_leds: int) -> np.ndarray:
    """Emission axis of each LED in W: straight down (-z) for a ceiling-mounted grid."""
    return np.tile(np.array([0.0, 0.0, -1.0]), (n_leds, 1))
