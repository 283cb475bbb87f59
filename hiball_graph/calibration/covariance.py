"""Marginal covariances of the calibrated LEDs (3x3 each, m²).

Two methods, same numbers (a test checks one against the other):
- ``"schur"`` (default): the whitened sparse Jacobian J of the linearized graph at the solution
  (``GaussianFactorGraph.sparseJacobian_``: robust weights and noise models baked in), the
  information H = JᵀJ, split into the LED blocks C (block-diagonal: no factor links two LEDs) and
  the rest (poses, bar translations) P. With the reduced system S = H_pp - H_pl C⁻¹ H_lp:
      Σ_pp = S⁻¹ (dense, 6·poses + 3·bar translations),
      Σ_jj = C_j⁻¹ + W_j Σ_pp W_jᵀ,  W_j = C_j⁻¹ H_{l_j p}.
  One sparse product, one dense inverse of S and a few sparse-dense products: about a second for
  a thesis-scale campaign (2,800 LEDs, 432 poses).
- ``"gtsam"``: ``gtsam.Marginals(graph, values).marginalCovariance(L(j))`` per LED; exact too,
  but the per-key Bayes-tree shortcuts make it slower on large ceilings (see tools/bench).

The covariance is that of the gauge the graph defines (LED priors at the nominal map, or the
first pose fixed); see ``solve`` for the frame the result is finally expressed in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np
import scipy.linalg
import scipy.sparse as sp

from hiball_graph.keys import L, parse

METHODS = ("schur", "gtsam")


# tangent dimension of each kind of variable that is not 3-dimensional (Point3, Rot3)
_DIMS = {"pose": 6, "view_calibration": 5, "led_coefficient": 1}


def _column_layout(values: gtsam.Values, keys: list[int]) -> dict[int, tuple[int, int]]:
    """(offset, dim) of each key in GTSAM's default ordering (sorted keys)."""
    layout, offset = {}, 0
    for key in sorted(keys):
        dim = _DIMS.get(parse(key)[0], 3)
        layout[key] = (offset, dim)
        offset += dim
    return layout


def whitened_jacobian(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values
) -> tuple[sp.csc_matrix, dict[int, tuple[int, int]]]:
    """Sparse whitened Jacobian of ``graph`` at ``values`` and the (offset, dim) of each key."""
    lin = graph.linearize(values)
    keys = list(lin.keys())
    layout = _column_layout(values, keys)
    n = sum(d for _, d in layout.values())
    ijs = lin.sparseJacobian_()
    i = ijs[0].astype(np.int64) - 1
    j = ijs[1].astype(np.int64) - 1
    keep = j < n  # the last column is the right-hand side b
    m = int(i.max()) + 1 if i.size else 0
    J = sp.csc_matrix((ijs[2][keep], (i[keep], j[keep])), shape=(m, n))
    return J, layout


@dataclass(frozen=True)
class LedInformation:
    """The information matrix at a solution, reduced on the non-LED variables (see module).

    ``seen`` are the LED ids that are variables (sorted: block b is LED seen[b]).
    """

    seen: np.ndarray  # (m,)
    C_inv: np.ndarray  # (m, 3, 3) inverse LED blocks of H
    W: sp.csr_matrix  # (3m, n_p) C^-1 H_lp
    Sigma_pp: np.ndarray  # (n_p, n_p) covariance of the non-LED variables
    pose_offsets: dict[int, int] = field(default_factory=dict)  # pose index -> row in Sigma_pp
    # every non-LED key -> (row in Sigma_pp, dim): e.g. the head's or the LED coefficients'
    offsets: dict[int, tuple[int, int]] = field(default_factory=dict)
    S_chol: np.ndarray | None = None  # lower Cholesky factor of S = Sigma_pp^-1 (for draws)

    def sample(self, rng: np.random.Generator, k: int) -> tuple[np.ndarray, np.ndarray]:
        """k joint draws from N(0, H^-1): (non-LED variables (k, n_p) in the order of
        ``Sigma_pp``, LEDs (k, m, 3) in the order of ``seen``). δx_p = L_S^-T z has covariance
        S^-1 = Σ_pp; given δx_p the LEDs are N(-W δx_p, C^-1) (H's block structure)."""
        n_p = self.Sigma_pp.shape[0]
        m = len(self.seen)
        L = (
            self.S_chol
            if self.S_chol is not None
            else np.linalg.cholesky(np.linalg.inv(self.Sigma_pp))
        )
        xp = scipy.linalg.solve_triangular(L.T, rng.standard_normal((n_p, k)), lower=False)
        lc = np.linalg.cholesky(self.C_inv)  # (m, 3, 3)
        el = -(self.W @ xp).T.reshape(k, m, 3)
        el += np.einsum("mij,kmj->kmi", lc, rng.standard_normal((k, m, 3)))
        return xp.T, el

    def marginals(self) -> np.ndarray:
        """(m, 3, 3) marginal covariance of every LED of ``seen``: C_j⁻¹ + W_j Σ_pp W_jᵀ, each
        W_j restricted to the few columns (its poses, and whatever else its sightings touch)
        where it is not zero."""
        W = self.W.tocsr()
        W.sort_indices()
        out = self.C_inv.copy()
        indptr, indices, data = W.indptr, W.indices, W.data
        for b in range(len(self.seen)):
            lo, hi = indptr[3 * b], indptr[3 * b + 3]
            if hi == lo:
                continue
            cols = np.unique(indices[lo:hi])
            Wb = np.zeros((3, len(cols)))
            for r in range(3):
                a, z = indptr[3 * b + r], indptr[3 * b + r + 1]
                Wb[r, np.searchsorted(cols, indices[a:z])] = data[a:z]
            out[b] += Wb @ self.Sigma_pp[np.ix_(cols, cols)] @ Wb.T
        return 0.5 * (out + np.swapaxes(out, 1, 2))

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """H^-1 applied to right-hand sides that live on the LED variables only.

        ``rhs`` (3m, k) in the order of ``seen``; returns the LED rows (3m, k) of H^-1 rhs,
        i.e. Sigma_ll rhs (the covariance times a few vectors, without forming Sigma_ll).
        """
        r_l = np.asarray(rhs, dtype=float)
        m = len(self.seen)
        cr = np.einsum("bij,bjk->bik", self.C_inv, r_l.reshape(m, 3, -1)).reshape(3 * m, -1)
        x_p = -self.Sigma_pp @ (self.W.T @ r_l)
        return cr - self.W @ x_p

    def solve_full(self, r_l: np.ndarray, r_p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """H^-1 r for one right-hand side on every variable: r_l (3m,) on the LEDs (order of
        ``seen``), r_p (n_p,) on the others (order of ``Sigma_pp``); returns (x_l, x_p).
        With H = [[C, B], [Bᵀ, D]]: x_p = Σ_pp (r_p - Wᵀ r_l), x_l = C⁻¹ r_l - W x_p."""
        r_l = np.asarray(r_l, dtype=float).reshape(-1)
        m = len(self.seen)
        x_p = self.Sigma_pp @ (np.asarray(r_p, dtype=float) - self.W.T @ r_l)
        cr = np.einsum("bij,bj->bi", self.C_inv, r_l.reshape(m, 3)).reshape(-1)
        return cr - self.W @ x_p, x_p

    def led_cross_pose_functional(self, g: np.ndarray) -> tuple[np.ndarray, float]:
        """For a scalar s = gᵀ δx_p, linear in the non-LED variables (``g`` (n_p,) in the
        order of ``Sigma_pp``): (Cov(LED_b, s) (m, 3), Var(s)). Σ_lp = -W Σ_pp."""
        q = self.Sigma_pp @ np.asarray(g, dtype=float)
        return -(self.W @ q).reshape(len(self.seen), 3), float(g @ q)


def led_information(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> LedInformation:
    """Schur-reduced information of ``graph`` at ``values`` (every LED eliminated)."""
    J, layout = whitened_jacobian(graph, values)
    H = (J.T @ J).tocsc()
    is_led = np.zeros(H.shape[0], dtype=bool)
    seen = []
    pose_offsets, offsets, other = {}, {}, 0
    for key in sorted(layout):
        kind, index = parse(key)
        off, dim = layout[key]
        if kind == "led":
            is_led[off : off + dim] = True
            seen.append(index)
        else:
            if kind == "pose":
                pose_offsets[index] = other
            offsets[key] = (other, dim)
            other += dim
    led_cols = np.flatnonzero(is_led)  # sorted keys: LED blocks of 3 in ascending id order
    other_cols = np.flatnonzero(~is_led)
    n_l = len(led_cols) // 3
    coo = H[led_cols][:, led_cols].tocoo()
    same = (coo.row // 3) == (coo.col // 3)  # H_ll is block-diagonal: keep its 3x3 blocks
    blocks = np.zeros((n_l, 3, 3))
    np.add.at(blocks, (coo.row[same] // 3, coo.row[same] % 3, coo.col[same] % 3), coo.data[same])
    C_inv = np.linalg.inv(blocks)
    Hpl = H[other_cols][:, led_cols].tocsr()
    W = (sp.block_diag(list(C_inv), format="csr") @ Hpl.T).tocsr()  # C^-1 H_lp, (3 n_l, n_p)
    S = H[other_cols][:, other_cols].toarray() - (Hpl @ W).toarray()
    S = 0.5 * (S + S.T)
    L_S = scipy.linalg.cholesky(S, lower=True)
    Sigma_pp = scipy.linalg.cho_solve((L_S, True), np.eye(S.shape[0]))
    return LedInformation(
        np.array(seen, dtype=np.int64), C_inv, W, Sigma_pp, pose_offsets, offsets, L_S
    )


def led_covariances_schur(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, led_ids: np.ndarray
) -> np.ndarray:
    """(m, 3, 3) marginal covariances of LEDs ``led_ids`` by the Schur complement (see module)."""
    info = led_information(graph, values)
    pos = {int(j): b for b, j in enumerate(info.seen)}
    return info.marginals()[[pos[int(j)] for j in led_ids]]


def led_covariances_gtsam(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, led_ids: np.ndarray
) -> np.ndarray:
    """(m, 3, 3) marginal covariances from ``gtsam.Marginals`` (one call per LED)."""
    marginals = gtsam.Marginals(graph, values)
    return np.array([marginals.marginalCovariance(L(int(j))) for j in led_ids]).reshape(-1, 3, 3)


def led_covariances(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, led_ids: np.ndarray, method: str
) -> np.ndarray:
    """Marginal LED covariances (m, 3, 3) by ``method`` in METHODS."""
    if method == "schur":
        return led_covariances_schur(graph, values, led_ids)
    if method == "gtsam":
        return led_covariances_gtsam(graph, values, led_ids)
    raise ValueError(f"covariance method {method!r} is not one of {METHODS}")
