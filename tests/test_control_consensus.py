"""The consensus term (Laplacian form == explicit sum), its operator, and the topologies."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_formation.control import (
    LaplacianOperator,
    consensus_term,
    laplacian,
    tracking_term,
)
from gcs_formation.control import topology as topo
from gcs_formation.control.sal import sal


def explicit_sum(x, v, offsets, a, gamma):
    n = x.shape[0]
    out = np.zeros((n, 3))
    for i in range(n):
        for j in range(n):
            out[i] += a[i, j] * ((x[i] - offsets[i]) - (x[j] - offsets[j])
                                 + gamma * (v[i] - v[j]))
    return out


@pytest.mark.parametrize("n", [1, 2, 5, 80])
def test_consensus_equals_explicit_sum_directed_weighted(n):
    rng = np.random.default_rng(n)
    x, v, off = rng.normal(size=(3, n, 3))
    a = rng.uniform(0, 2, size=(n, n)) * (rng.uniform(size=(n, n)) < 0.3)   # directed, sparse
    np.fill_diagonal(a, rng.uniform(0, 1, n))   # the diagonal must not matter
    want = explicit_sum(x, v, off, a, 3.0)
    np.testing.assert_allclose(consensus_term(x, v, off, a, gamma=3.0), want, atol=1e-12)
    op = LaplacianOperator(a)
    np.testing.assert_allclose(consensus_term(x, v, off, op, gamma=3.0), want, atol=1e-12)


def test_sparse_operator_matches_dense_on_a_big_ring():
    n = 500
    names = [f"v{i}" for i in range(n)]
    a = topo.adjacency(names, "ring")
    op = LaplacianOperator(a)
    assert op._sparse
    y = np.random.default_rng(0).normal(size=(n, 3))
    np.testing.assert_allclose(op.apply(y), laplacian(a) @ y, atol=1e-12)


def test_consensus_vanishes_in_formation():
    rng = np.random.default_rng(1)
    off = rng.normal(size=(6, 3))
    a = topo.adjacency([str(i) for i in range(6)], "complete")
    x = off + np.array([3.0, -2.0, 7.0])       # any common translation
    v = np.tile([0.4, 0.1, -0.2], (6, 1))      # any common velocity
    np.testing.assert_allclose(consensus_term(x, v, off, a, gamma=3.0), 0, atol=1e-12)
    x[2] += 0.1
    assert np.abs(consensus_term(x, v, off, a, gamma=3.0)).max() > 0.05


def test_consensus_active_mask_drops_rows_and_columns():
    rng = np.random.default_rng(4)
    x, v, off = rng.normal(size=(3, 5, 3))
    a = topo.adjacency(list("abcde"), "ring")
    active = np.array([True, True, False, True, True])
    got = consensus_term(x, v, off, LaplacianOperator(a), gamma=2.0, active=active)
    a2 = a.copy()
    a2[2, :] = 0
    a2[:, 2] = 0
    np.testing.assert_allclose(got, explicit_sum(x, v, off, a2, 2.0), atol=1e-12)


def test_laplacian_rows_sum_to_zero_and_rejects_bad():
    a = topo.adjacency(list("abcd"), "chain")
    lap = laplacian(a)
    np.testing.assert_allclose(lap.sum(axis=1), 0)
    np.testing.assert_allclose(np.diag(lap), [1, 2, 2, 1])
    with pytest.raises(ValueError, match="square"):
        laplacian(np.zeros((2, 3)))
    with pytest.raises(ValueError, match=">= 0"):
        laplacian(-np.eye(2))


def test_tracking_term_is_pinned_sal():
    rng = np.random.default_rng(9)
    e_x, e_v = rng.normal(scale=0.02, size=(2, 4, 3))
    pin = np.array([1.0, 0.0, 1.0, 0.5])
    got = tracking_term(e_x, e_v, pin, alpha=10, gamma=3, a=0.1, delta=0.01)
    want = pin[:, None] * (sal(e_x, 10, 0.1, 0.01) + sal(e_v, 30, 0.1, 0.01))
    np.testing.assert_allclose(got, want)
    np.testing.assert_array_equal(got[1], 0)


# --- topology -----------------------------------------------------------------------------

def test_named_topologies():
    names = ["a", "b", "c", "d"]
    ring = topo.adjacency(names, "ring")
    np.testing.assert_array_equal(ring, [[0, 1, 0, 1], [1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0]])
    chain = topo.adjacency(names, "chain")
    np.testing.assert_array_equal(chain, [[0, 1, 0, 0], [1, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0]])
    comp = topo.adjacency(names, "complete")
    np.testing.assert_array_equal(comp, np.ones((4, 4)) - np.eye(4))
    np.testing.assert_array_equal(topo.adjacency(names, "none"), np.zeros((4, 4)))
    np.testing.assert_array_equal(topo.adjacency(["a", "b"], "ring"), [[0, 1], [1, 0]])
    np.testing.assert_array_equal(topo.adjacency(["a"], "ring"), [[0]])


def test_explicit_edges_undirected_and_directed():
    names = ["a", "b", "c"]
    und = topo.adjacency(names, edges=[("a", "b"), ("b", "c")], weight=2.0)
    np.testing.assert_array_equal(und, [[0, 2, 0], [2, 0, 2], [0, 2, 0]])
    dire = topo.adjacency(names, edges=[("a", "b")], directed=True)
    np.testing.assert_array_equal(dire, [[0, 1, 0], [0, 0, 0], [0, 0, 0]])


@pytest.mark.parametrize(("kwargs", "message"), [
    (dict(edges=[("a", "b"), ("b", "zed")]), "unknown vehicle 'zed' in edge 1"),
    (dict(kind="star"), "unknown topology kind 'star'"),
    (dict(edges=[("a", "a")]), "edge 0: a vehicle cannot be linked to itself"),
    (dict(edges=[("a", "b", "c")]), "edge 0: expected a pair"),
    (dict(edges=["ab"]), "edge 0: expected a pair"),
    (dict(), "exactly one of"),
    (dict(kind="ring", edges=[]), "exactly one of"),
])
def test_topology_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        topo.adjacency(["a", "b", "c"], **kwargs)


def test_pinning_and_duplicates():
    np.testing.assert_array_equal(topo.pinning(["a", "b"]), [1, 1])
    np.testing.assert_array_equal(topo.pinning(["a", "b", "c"], ["c"]), [0, 0, 1])
    with pytest.raises(ValueError, match="unknown vehicle 'q' in the leader's links"):
        topo.pinning(["a"], ["q"])
    with pytest.raises(ValueError, match="duplicate vehicle name 'a'"):
        topo.adjacency(["a", "a"], "ring")


@pytest.mark.parametrize("n", [6, 200])
def test_operator_active_mask_dense_and_sparse(n):
    rng = np.random.default_rng(n + 1)
    a = topo.adjacency([str(i) for i in range(n)], "ring") * rng.uniform(0.5, 2, (n, n))
    y = rng.normal(size=(n, 3))
    active = rng.uniform(size=n) < 0.7
    a2 = a * active[:, None] * active[None, :]
    got = LaplacianOperator(a).apply(y, active)
    np.testing.assert_allclose(got, laplacian(a2) @ y, atol=1e-12)
    np.testing.assert_array_equal(got[~active], 0)
