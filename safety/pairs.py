"""The pairs of agents, numbered: what every pairwise constraint, barrier row and feature uses.

Pairs are ``(i, j)`` with ``i < j`` in row-major order; numpy alone (the spatial index that finds
the pairs near each other is ``safety/neighbours.py``, on scipy).

Example::

    i, j = pair_indices(3)              # [0, 0, 1], [1, 2, 2]
    pair_positions(i, j, 3)             # [0, 1, 2]
"""

from __future__ import annotations

import functools

import numpy as np


@functools.lru_cache(maxsize=64)
def pair_indices(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays ``(i, j)`` of all pairs ``i < j`` among ``n`` agents, in row-major order.

    Cached per ``n`` (``np.triu_indices`` costs 80 us at 64 agents, and the summary and the
    dense layers ask every tick); the arrays are read-only.
    """
    i, j = np.triu_indices(n, k=1)
    i.flags.writeable = False
    j.flags.writeable = False
    return i, j


def pair_positions(i: np.ndarray, j: np.ndarray, n: int) -> np.ndarray:
    """The index of each pair ``(i, j)``, ``i < j``, among all pairs of ``n`` in row-major order."""
    i = np.asarray(i, dtype=np.intp)
    return i * (2 * n - i - 1) // 2 + (np.asarray(j, dtype=np.intp) - i - 1)
