"""Correction tables from calibration residuals (thesis §2.3, §3.2-3.3; docs/system.md: head).

One table per view and LED distance: a 25x25 grid of (du, dv) over [-1, 1]^2, bilinearly
interpolated (``head.CorrectionTable``), with ideal = measured + d(measured). The target of d at a
measured point is predicted - measured, the residual of the fitted pinhole model.

Fit: regularized least squares on the bilinear basis. With A (N x n^2) the bilinear weights of each
measured point on the grid nodes, W the inverse variances and D the second differences along u,
along v and the mixed difference, the nodes g minimize

    |W^(1/2) (A g - r)|^2 + lambda |D g|^2,   lambda = smoothing * trace(A^T W A) / n^2,

i.e. ``smoothing`` is relative to the mean data weight per node. Nodes without data are filled by
the curvature penalty (a smooth, nearly linear extension), so the table is defined on the whole
sensor even though only |u|, |v| <= 0.8 carries data.

``tables_from_function`` fits the tables to a known distortion function instead of residuals
(noise-free, on a dense grid): the best correction a table can represent, e.g. for a simulated
head whose distortion is known.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from hiball_graph.head import N_VIEWS, TABLE_SIZE, CorrectionTable

__all__ = ["bilinear_basis", "fit_table", "second_difference_operator", "tables_from_function"]


def bilinear_basis(uv: np.ndarray, size: int = TABLE_SIZE) -> sp.csr_matrix:
    """Sparse (N, size^2) bilinear weights of points uv (N, 2) on the grid (node index iv*size+iu),
    with the same clamping as ``CorrectionTable.offset``."""
    uv = np.atleast_2d(np.asarray(uv, dtype=float))
    n = size
    g = (np.clip(uv, -1.0, 1.0) + 1.0) * 0.5 * (n - 1)
    i0 = np.clip(np.floor(g).astype(np.int64), 0, n - 2)
    f = g - i0
    iu, iv = i0[:, 0], i0[:, 1]
    fu, fv = f[:, 0], f[:, 1]
    rows = np.repeat(np.arange(len(uv)), 4)
    cols = np.stack([iv * n + iu, iv * n + iu + 1, (iv + 1) * n + iu, (iv + 1) * n + iu + 1], 1)
    w = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], 1)
    return sp.csr_matrix((w.ravel(), (rows, cols.ravel())), shape=(len(uv), n * n))


def second_difference_operator(size: int = TABLE_SIZE) -> sp.csr_matrix:
    """Stacked second differences along u, along v and the mixed one, on the size x size grid."""
    n = size
    D1 = sp.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(n - 2, n))
    F1 = sp.diags([-1.0, 1.0], [0, 1], shape=(n - 1, n))
    eye = sp.identity(n)
    Duu = sp.kron(eye, D1)  # along u (fast index)
    Dvv = sp.kron(D1, eye)
    Duv = sp.kron(F1, F1) * np.sqrt(2.0)
    return sp.vstack([Duu, Dvv, Duv]).tocsr()


def fit_table(
    view: int,
    distance_m: float,
    uv_measured: np.ndarray,
    offsets: np.ndarray,
    sigma: np.ndarray | None = None,
    size: int = TABLE_SIZE,
    smoothing: float = 0.05,
) -> CorrectionTable:
    """Correction table whose d(measured) fits ``offsets`` (N, 2) = predicted - measured.

    ``sigma`` (N, 2) weights the points (default: equal weights); see the module docstring for the
    regularization. Returns a ``head.CorrectionTable``.
    """
    uv = np.atleast_2d(np.asarray(uv_measured, dtype=float))
    r = np.atleast_2d(np.asarray(offsets, dtype=float))
    if uv.shape != r.shape or uv.shape[1] != 2:
        raise ValueError(f"fit_table: uv {uv.shape} and offsets {r.shape} must both be (N, 2)")
    A = bilinear_basis(uv, size)
    D = second_difference_operator(size)
    DtD = (D.T @ D).tocsc()
    grids = []
    for k in range(2):
        w = np.ones(len(uv)) if sigma is None else 1.0 / np.asarray(sigma, float)[:, k] ** 2
        w = w / np.mean(w)
        AtW = A.T.multiply(w[None, :]).tocsr()
        N = (AtW @ A).tocsc()
        lam = smoothing * N.diagonal().sum() / size**2
        g = spla.spsolve((N + lam * DtD).tocsc(), AtW @ r[:, k])
        grids.append(np.asarray(g).reshape(size, size))
    return CorrectionTable(int(view), float(distance_m), grids[0], grids[1])


def tables_from_function(
    measured_from_ideal: Callable[[np.ndarray, np.ndarray], np.ndarray],
    views: Iterable[int] = range(N_VIEWS),
    distance_m: float = 1.0,
    size: int = TABLE_SIZE,
    samples: int = 161,
    smoothing: float = 1e-4,
) -> tuple[CorrectionTable, ...]:
    """One table per view fitted to a known distortion, noise-free.

    ``measured_from_ideal(views (N,), uv_ideal (N, 2)) -> uv_measured (N, 2)`` is sampled on a
    ``samples`` x ``samples`` grid of ideal points over [-1, 1]^2; the points measured inside
    [-1, 1]^2 are fitted with targets ideal - measured (``fit_table``, equal weights). The
    distortion is taken as distance-independent: one table per view at ``distance_m``.
    """
    t = np.linspace(-1.0, 1.0, samples)
    ideal = np.stack(np.meshgrid(t, t, indexing="xy"), axis=-1).reshape(-1, 2)
    tables = []
    for v in views:
        measured = np.asarray(measured_from_ideal(np.full(len(ideal), int(v)), ideal), float)
        inside = np.all(np.isfinite(measured), axis=1) & np.all(np.abs(measured) <= 1.0, axis=1)
        tables.append(
            fit_table(
                int(v),
                distance_m,
                measured[inside],
                ideal[inside] - measured[inside],
                size=size,
                smoothing=smoothing,
            )
        )
    return tuple(tables)
