"""The consensus part of the law (ERRATA.md §2).

    u_i = a_d − pinning_i·[sal(E_x, α, a, δ) + sal(E_v, α·γ, a, δ)]
              − Σ_j a_ij [ (x_i − δ_i) − (x_j − δ_j) + γ (v_i − v_j) ] + F_i

with E_x = x_i − δ_i − x_d and E_v = v_i − v_d. The neighbour sum is the graph Laplacian
L = D − A (D the row sums of A) applied to the offset positions and velocities:
Σ_j a_ij[(y_i − y_j)] = (L @ Y)_i, so we evaluate L @ (X − Δ + γV) in one product and never loop
over vehicles. Rows of A are "who i listens to"; a directed graph is fine.
"""

from __future__ import annotations

import numpy as np

from .gains import ControlInputError
from .sal import sal

__all__ = ["LaplacianOperator", "consensus_term", "laplacian", "tracking_term"]


def laplacian(adjacency: np.ndarray) -> np.ndarray:
    """L = diag(A·1) − A for an (n, n) adjacency with a_ij >= 0; the diagonal of A is ignored."""
    a = np.array(adjacency, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ControlInputError(f"adjacency: expected a square (n, n) array, got {a.shape}")
    if not np.isfinite(a).all():
        raise ControlInputError("adjacency: non-finite value")
    if (a < 0).any():
        raise ControlInputError("adjacency: expected a_ij >= 0")
    np.fill_diagonal(a, 0.0)
    return np.diag(a.sum(axis=1)) - a


class LaplacianOperator:
    """L @ Y for a fixed graph, dense for small or dense graphs and edge-list for sparse ones.

    A 1,000-vehicle ring as a dense matrix costs a (1000×1000)·(1000×3) product per step; as an
    edge list it is three ``bincount`` calls over 2,000 edges. Same numbers either way.
    """

    #: Above this many vehicles a graph with density below 10 % is applied as an edge list.
    SPARSE_MIN_N = 64

    def __init__(self, adjacency: np.ndarray) -> None:
        self.matrix = laplacian(adjacency)
        n = self.matrix.shape[0]
        a = -self.matrix.copy()
        np.fill_diagonal(a, 0.0)
        self.adjacency = a
        rows, cols = np.nonzero(a)
        self.n = n
        self._sparse = n >= self.SPARSE_MIN_N and rows.size < 0.1 * n * n
        self._rows = rows
        self._cols = cols
        self._w = a[rows, cols]
        self._deg = np.diag(self.matrix).copy()

    def apply(self, y: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
        """Return L @ y for y of shape (n, 3); with ``active`` (n,) bool, the Laplacian of the
        graph with every inactive vehicle's row and column removed (their rows come out 0)."""
        if active is None:
            if not self._sparse:
                return self.matrix @ y
            w, deg = self._w, self._deg
        else:
            m = np.asarray(active, dtype=np.float64)
            if not self._sparse:
                a = self.adjacency * m[:, None] * m[None, :]
                return a.sum(axis=1)[:, None] * y - a @ y
            w = self._w * m[self._rows] * m[self._cols]
            deg = np.bincount(self._rows, weights=w, minlength=self.n)
        if self._rows.size == 0:
            return np.zeros_like(y)
        wy = y[self._cols] * w[:, None]
        nb = np.stack([np.bincount(self._rows, weights=wy[:, k], minlength=self.n)
                       for k in range(y.shape[1])], axis=1)
        return deg[:, None] * y - nb


def consensus_term(x: np.ndarray, v: np.ndarray, offsets: np.ndarray,
                   graph: np.ndarray | LaplacianOperator, *, gamma: float,
                   active: np.ndarray | None = None) -> np.ndarray:
    """Σ_j a_ij[(x_i − δ_i) − (x_j − δ_j) + γ (v_i − v_j)] for every i, as L @ (X − Δ + γV).

    ``x``, ``v``, ``offsets``: (n, 3) (m, m/s, m); ``graph``: the (n, n) adjacency or a prebuilt
    LaplacianOperator. Returns (n, 3) m/s^2 (to be subtracted). Zero when every vehicle sits at
    its offset relative to the others with equal velocities. ``active`` (n,) bool removes
    inactive vehicles from the graph (their rows and columns), giving them a zero term.
    """
    y = np.asarray(x, dtype=np.float64) - np.asarray(offsets, dtype=np.float64) \
        + gamma * np.asarray(v, dtype=np.float64)
    op = graph if isinstance(graph, LaplacianOperator) else LaplacianOperator(graph)
    return op.apply(y, active)


def tracking_term(e_x: np.ndarray, e_v: np.ndarray, pinning: np.ndarray, *, alpha: float,
                  gamma: float, a: float, delta: float) -> np.ndarray:
    """pinning_i·[sal(E_x, α, a, δ) + sal(E_v, α·γ, a, δ)], (n, 3) m/s^2 (to be subtracted).

    ``e_x`` = x_i − δ_i − x_d (m), ``e_v`` = v_i − v_d (m/s), both (n, 3); ``pinning`` (n,) is
    the weight of each vehicle's link to the leader reference (0 = not linked).
    """
    return np.asarray(pinning, dtype=np.float64)[:, None] * (
        sal(e_x, alpha, a, delta) + sal(e_v, alpha * gamma, a, delta))
