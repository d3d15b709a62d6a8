"""The geometric safe zone Z of a mission, evaluated on joint states.

Every constraint is written as a margin that is non-negative exactly when it holds:

* collision, per pair ``i < j``: ``|p_i - p_j| - d_min``
* connectivity, per pair: ``d_max - |p_i - p_j|``
* obstacle, per agent and obstacle: ``|p_i - c_k| - (r_k + clearance)``
* boundary, per agent: the distance from ``p_i`` to the nearest side of B, less the margin

All functions take states of shape ``(..., N, 3)`` (any leading batch shape, for the shield's
rollouts) and return arrays with the same leading shape. The pair margins can be restricted to
some pairs (:class:`PairSubset`; the sparse shield checks only the pairs that can reach their
bound within its horizon).

Example::

    zone = SafeZone(mission.zone)
    zone.violations(state)      # {"collision": 0.0, "connectivity": 0.12, ...} worst amounts, m
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from flightlab.mission import ZoneSpec
from safety.pairs import pair_indices  # noqa: F401 - used here and re-exported

CONSTRAINT_TYPES: tuple[str, ...] = ("collision", "connectivity", "obstacle", "boundary")


def separations(state: np.ndarray) -> np.ndarray:
    """Pairwise distances ``(..., P)`` between agents, pairs in :func:`pair_indices` order, m."""
    pos = np.asarray(state)[..., :2]
    i, j = pair_indices(pos.shape[-2])
    return pair_distances(pos, i, j)


def pair_distances(state: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Distances ``(..., P)`` between the agents of the pairs ``(i[p], j[p])``, m."""
    pos = np.asarray(state)[..., :2]
    d = pos[..., i, :] - pos[..., j, :]
    # The sum of squares in np.linalg.norm's order (the same numbers), without its overhead.
    return np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])


class PairSubset(NamedTuple):
    """The pairs ``(i, j)`` whose collision and connectivity margins are wanted."""

    collision: tuple[np.ndarray, np.ndarray]
    connectivity: tuple[np.ndarray, np.ndarray]


def obstacle_distances(state: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Distance of every agent's centre to every obstacle's centre, ``(..., N, K)``, m."""
    pos = np.asarray(state)
    dx = pos[..., :, None, 0] - centres[:, 0]
    dy = pos[..., :, None, 1] - centres[:, 1]
    # np.linalg.norm's arithmetic over (dx, dy): the same numbers, in 0.33-0.72x its time
    # (bench/bench_margins.py).
    return np.sqrt(dx * dx + dy * dy)


@dataclass(frozen=True)
class Margins:
    """Constraint margins of one or many states (negative = violated), m.

    Arrays have the state's leading shape followed by: ``collision`` and ``connectivity`` ``(P,)``,
    ``obstacle`` ``(N, K)``, ``boundary`` ``(N,)``. A constraint the mission does not enforce has a
    trailing size of 0.
    """

    collision: np.ndarray
    connectivity: np.ndarray
    obstacle: np.ndarray
    boundary: np.ndarray

    def worst(self, kind: str) -> np.ndarray:
        """The smallest margin of one constraint type, over its pairs/agents (+inf if none)."""
        m = getattr(self, kind)
        lead = m.shape[:-2] if kind == "obstacle" else m.shape[:-1]
        flat = m.reshape(lead + (-1,))
        if flat.shape[-1] == 0:
            return np.full(lead, np.inf)
        return flat.min(axis=-1)


class SafeZone:
    """The analytic constraints of a safe zone; holds configuration only."""

    def __init__(self, zone: ZoneSpec) -> None:
        self.n_agents = zone.n_agents
        self.d_min = zone.min_separation_m
        self.d_max = zone.max_separation_m
        self.centres = np.array([o.centre for o in zone.obstacles], dtype=float).reshape(-1, 2)
        radii = np.array([o.radius_m for o in zone.obstacles], dtype=float)
        self.keep_out = radii + (zone.clearance_m or 0.0)
        self.obstacles_on = zone.clearance_m is not None and len(zone.obstacles) > 0
        ws = zone.workspace
        self.bounds = np.array([ws.x[0], ws.x[1], ws.y[0], ws.y[1]])
        self.boundary_margin = zone.boundary_margin_m

    def margins(self, state: np.ndarray, pairs: PairSubset | None = None) -> Margins:
        """All constraint margins of ``state`` ``(..., N, 3)``; with ``pairs``, the collision
        and connectivity margins of those pairs only (in their order)."""
        state = np.asarray(state, dtype=float)
        lead = state.shape[:-2]
        n = state.shape[-2]
        empty_p = np.zeros(lead + (0,))
        if pairs is None:
            sep = separations(state) if n > 1 else empty_p
            collision = sep - self.d_min if self.d_min is not None else empty_p
            connectivity = self.d_max - sep if self.d_max is not None else empty_p
        else:
            collision = connectivity = empty_p
            if self.d_min is not None:
                collision = pair_distances(state, *pairs.collision) - self.d_min
            if self.d_max is not None:
                connectivity = self.d_max - pair_distances(state, *pairs.connectivity)
        if self.obstacles_on:
            obstacle = obstacle_distances(state, self.centres) - self.keep_out
        else:
            obstacle = np.zeros(lead + (n, 0))
        if self.boundary_margin is not None:
            x, y = state[..., 0], state[..., 1]
            b = self.bounds
            inside = np.minimum(np.minimum(np.minimum(x - b[0], b[1] - x), y - b[2]), b[3] - y)
            boundary = inside - self.boundary_margin
        else:
            boundary = np.zeros(lead + (0,))
        return Margins(collision, connectivity, obstacle, boundary)

    def flat_margins(self, state: np.ndarray, pairs: PairSubset | None = None) -> np.ndarray:
        """Every margin of ``state`` ``(..., N, 3)`` in one array ``(..., E)``, in a fixed order
        (with ``pairs``: only those pairs' margins, see :meth:`margins`)."""
        m = self.margins(state, pairs)
        lead = np.asarray(state).shape[:-2]
        parts = [m.collision, m.connectivity, m.obstacle.reshape(lead + (-1,)), m.boundary]
        return np.concatenate(parts, axis=-1)

    def violations(self, state: np.ndarray) -> dict[str, np.ndarray]:
        """Per constraint type, the amount by which ``state`` violates it (0 where it holds), m."""
        m = self.margins(state)
        return {k: np.maximum(-m.worst(k), 0.0) for k in CONSTRAINT_TYPES}

    def is_safe(self, state: np.ndarray) -> np.ndarray:
        """True where every constraint holds (shape: the state's leading shape)."""
        m = self.margins(state)
        ok = np.ones(np.asarray(state).shape[:-2], bool)
        for k in CONSTRAINT_TYPES:
            ok &= m.worst(k) >= 0.0
        return ok
