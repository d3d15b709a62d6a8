"""Which pairs of agents can interact: the spatial index behind the sparse safety layers.

A pair row of the CBF-QP or a pair check of the shield matters only for pairs that are close
enough to collide (or far enough to lose each other) within the layer's horizon; the layers
derive that neighbourhood radius from the speed bounds (``docs/safety-chain.md``, "Sparse
pairs") and ask this module for the pairs inside it. The index is a k-d tree
(``scipy.spatial.cKDTree``) from :data:`BRUTE_FORCE_BELOW` agents on: at 64 agents it finds the
pairs within a radius in about 30 us, against 100 us for every pair's distance by numpy and
110 us for a uniform grid (cell list) in numpy, whose sorting and searching cost more than the
tree at these sizes; below, every pair's distance is cheaper (7 us at 2 agents, 14 us at 16,
against the tree's 15 and 20 us; measured in ``docs/safety-chain.md``).

Pairs come as index arrays ``(i, j)`` with ``i < j``, sorted row-major, the order of
:func:`safety.pairs.pair_indices`, so :func:`safety.pairs.pair_positions` gives each pair's place
in the full list (the row of the dense barrier).

Example::

    i, j = pairs_within(points, 0.9)       # every pair at most 0.9 m apart
    i, j = pairs_beyond(points, 2.4)       # every pair at least 2.4 m apart
    k = pair_positions(i, j, len(points))  # their indices among all pairs
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from safety.pairs import pair_indices

_EMPTY = np.zeros(0, dtype=np.intp)
#: Fewer agents than this: every pair's distance instead of the k-d tree (the measured crossover).
BRUTE_FORCE_BELOW = 24


def _brute(points: np.ndarray, keep: Callable[[np.ndarray], np.ndarray]) -> tuple[np.ndarray, ...]:
    i, j = pair_indices(len(points))
    d = points[i] - points[j]
    k = keep(d[:, 0] ** 2 + d[:, 1] ** 2)
    return i[k], j[k]


def _sorted(i: np.ndarray, j: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(i * n + j, kind="stable")
    return i[order].astype(np.intp), j[order].astype(np.intp)


def pairs_within(points: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Every pair ``i < j`` of ``points`` ``(N, 2)`` at most ``radius_m`` apart (row-major)."""
    n = len(points)
    if n < 2 or not radius_m >= 0.0:
        return _EMPTY, _EMPTY
    if n < BRUTE_FORCE_BELOW:
        return _brute(points, lambda d2: d2 <= radius_m * radius_m)
    found = cKDTree(points).query_pairs(float(radius_m), output_type="ndarray")
    if not len(found):
        return _EMPTY, _EMPTY
    return _sorted(found[:, 0], found[:, 1], n)


def pairs_beyond(points: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Every pair ``i < j`` of ``points`` ``(N, 2)`` at least ``radius_m`` apart (row-major).

    Two points within ``rho_i`` and ``rho_j`` of the centroid are at most ``rho_i + rho_j``
    apart, so a pair that far apart has a point farther than ``radius_m / 2`` from the centroid:
    only those are compared with every other point. A swarm smaller than the radius costs one
    pass over the points.
    """
    n = len(points)
    if n < 2:
        return _EMPTY, _EMPTY
    if radius_m <= 0.0:
        return pair_indices(n)
    if n < BRUTE_FORCE_BELOW:
        return _brute(points, lambda d2: d2 >= radius_m * radius_m)
    rho = np.linalg.norm(points - points.mean(axis=0), axis=1)
    outer = np.flatnonzero(rho >= 0.5 * radius_m)
    if not len(outer):
        return _EMPTY, _EMPTY
    d = np.linalg.norm(points[outer, None, :] - points[None, :, :], axis=-1)  # (K, N)
    a, b = np.nonzero(d >= radius_m)
    a = outer[a]
    # A pair of two outer points is found twice; keep it once (from its smaller index).
    once = (a < b) | (rho[b] < 0.5 * radius_m)
    a, b = a[once], b[once]
    return _sorted(np.minimum(a, b), np.maximum(a, b), n)


def smallest_reaching(
    alpha: Callable[[np.ndarray], np.ndarray], rate: float, h_max: float = 1e6
) -> float:
    """The smallest ``h >= 0`` (to bisection accuracy, from above) with ``alpha(h) >= rate``.

    ``alpha`` is an extended class-K function (increasing). Returns ``inf`` if even ``h_max``
    does not reach ``rate`` (then no row can be left out).
    """

    def reaches(h: float) -> bool:
        return float(np.asarray(alpha(np.array([h])))[0]) >= rate

    if reaches(0.0):
        return 0.0
    hi = 1e-3
    while not reaches(hi):
        hi *= 2.0
        if hi > h_max:
            return float("inf")
    lo = 0.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if reaches(mid):
            hi = mid
        else:
            lo = mid
    return hi
