"""Communication graphs over named vehicles: the adjacency (a_ij) and the leader pinning.

Named kinds (over the vehicles in the order given):
- ``ring``: i linked with i±1 (mod n), undirected; two vehicles give one link, one gives none;
- ``chain``: i linked with i+1, undirected, no wrap-around;
- ``complete``: every pair linked;
- ``none``: no vehicle-vehicle links (each vehicle follows the leader reference alone).
Explicit edges are pairs of names, undirected unless ``directed=True`` (then (i, j) means
"i listens to j": a_ij = 1). Unknown names raise ValueError naming the vehicle; the config
layer turns that into a ConfigError with the key path.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

__all__ = ["KINDS", "adjacency", "pinning"]

KINDS = ("ring", "chain", "complete", "none")


def _index(names: Sequence[str]) -> dict[str, int]:
    index: dict[str, int] = {}
    for k, name in enumerate(names):
        if name in index:
            raise ValueError(f"duplicate vehicle name {name!r}")
        index[name] = k
    return index


def adjacency(names: Sequence[str], kind: str | None = None, *,
              edges: Iterable[Sequence[str]] | None = None, directed: bool = False,
              weight: float = 1.0) -> np.ndarray:
    """The (n, n) float64 adjacency for ``names``, from a named ``kind`` or explicit ``edges``.

    Exactly one of ``kind`` / ``edges`` must be given. Raises ValueError for an unknown kind,
    an edge naming an unknown vehicle (``unknown vehicle 'x' in edge 2``), a self-loop or a
    malformed edge.
    """
    names = list(names)
    index = _index(names)
    n = len(names)
    a = np.zeros((n, n))
    if (kind is None) == (edges is None):
        raise ValueError("give exactly one of a topology kind or a list of edges")
    if kind is not None:
        if kind not in KINDS:
            raise ValueError(f"unknown topology kind {kind!r} (expected one of {', '.join(KINDS)})")
        i = np.arange(n)
        if kind == "ring" and n >= 2:
            a[i, (i + 1) % n] = weight
            a[(i + 1) % n, i] = weight
        elif kind == "chain" and n >= 2:
            a[i[:-1], i[1:]] = weight
            a[i[1:], i[:-1]] = weight
        elif kind == "complete":
            a[:, :] = weight
        np.fill_diagonal(a, 0.0)
        return a
    assert edges is not None
    for k, edge in enumerate(edges):
        if isinstance(edge, str) or len(edge) != 2:
            raise ValueError(f"edge {k}: expected a pair of vehicle names, got {edge!r}")
        src, dst = edge
        for name in (src, dst):
            if name not in index:
                raise ValueError(f"unknown vehicle {name!r} in edge {k}")
        if src == dst:
            raise ValueError(f"edge {k}: a vehicle cannot be linked to itself ({src!r})")
        a[index[src], index[dst]] = weight
        if not directed:
            a[index[dst], index[src]] = weight
    return a


def pinning(names: Sequence[str], linked: Iterable[str] | None = None) -> np.ndarray:
    """(n,) weights of each vehicle's link to the leader reference: 1.0 if linked, else 0.0.

    ``linked`` None links every vehicle (the paper's "leader linked to all"). Unknown names
    raise ValueError.
    """
    names = list(names)
    index = _index(names)
    if linked is None:
        return np.ones(len(names))
    out = np.zeros(len(names))
    for name in linked:
        if name not in index:
            raise ValueError(f"unknown vehicle {name!r} in the leader's links")
        out[index[name]] = 1.0
    return out
