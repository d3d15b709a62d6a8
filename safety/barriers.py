"""Barrier functions h(x) of the joint state, with their Jacobians, for the CBF-QP filter.

The filter works with any :class:`Barrier`: a set of ``m`` scalar functions ``h_j(x)`` of the
joint state ``x`` ``(N, 3)``, each non-negative on the safe set, returned with their Jacobians
``dh_j/dx`` ``(m, N, 3)`` and a static sparsity pattern ``(m, N)`` saying which agents each row
depends on (the QP's matrix is set up once with that pattern). The learned barrier of
``safety/learned.py`` (a later part) implements the same interface.

:class:`LookaheadBarriers` are the analytic barriers of the mission's safe zone Z (its
:class:`~flightlab.mission.ZoneSpec`); with
``lookahead_m=0`` they are exactly Z's constraints on the agents' positions, with gradients.

Why a look-ahead point. A unicycle's position ``p`` has ``dp/dt = v [cos th, sin th]``: a barrier
on ``p`` alone has ``L_g h = 0`` for ``omega`` (relative degree 2 in the turn rate), so the QP
could only brake, never steer. The point ``p~ = p + l [cos th, sin th]`` a distance ``l`` ahead
has ``dp~/dt = J(th) [v, omega]`` with ``J = [[cos, -l sin], [sin, l cos]]``, which is invertible
for ``l > 0``: every barrier on ``p~`` has relative degree 1 in both inputs. Since
``|p - p~| = l``, each constraint is tightened by the look-ahead distance so that safety of ``p~``
implies safety of ``p``:

* collision:    ``|p~_i - p~_j| - (d_min + 2 l) >= 0``  implies ``|p_i - p_j| >= d_min``
* connectivity: ``(d_max - 2 l) - |p~_i - p~_j| >= 0``  implies ``|p_i - p_j| <= d_max``
* obstacle:     ``|p~_i - c_k| - (r_k + clearance + l) >= 0``
* boundary:     four half-planes per agent, each shrunk by ``margin + l``

Rows are ordered: collision pairs, connectivity pairs, obstacles (agent-major), boundary.

:meth:`LookaheadBarriers.evaluate_rows` evaluates a selection of the rows only, each with the
(at most two) agents it depends on: the sparse CBF-QP filter's rows, whose number grows with the
agents, not with the pairs (``docs/safety-chain.md``, "Sparse pairs").

Example::

    b = LookaheadBarriers(mission.zone, lookahead_m=0.05)
    h, dh = b.evaluate(state)        # (m,), (m, N, 3)
    rows = b.evaluate_rows(state, b.select(collision=(i, j)))   # only those pairs' rows
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import numpy as np

from flightlab.mission import Actions, ZoneSpec
from safety.pairs import pair_indices, pair_positions


class Barrier(Protocol):
    """What the CBF-QP filter needs of a barrier."""

    #: Number of rows m.
    n_rows: int
    #: ``(m, N)`` bool: row j depends on agent i's state (the QP's sparsity pattern).
    pattern: np.ndarray
    #: A label per row, for the records (for example ``"collision:0-1"``).
    labels: tuple[str, ...]

    def evaluate(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``h`` ``(m,)`` and ``dh/dx`` ``(m, N, 3)`` at the joint state ``(N, 3)``."""
        ...

    def evaluate_batch(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`evaluate` of E joint states ``(E, N, 3)``: ``(E, m)`` and ``(E, m, N, 3)``."""
        ...


class RowSelection(NamedTuple):
    """Some rows of :class:`LookaheadBarriers`, by what they constrain (index arrays).

    ``collision`` and ``connectivity``: pairs ``(i, j)``, ``i < j``, row-major;
    ``obstacle``: ``(agent, obstacle)``; ``boundary``: ``(agent, side)`` with sides
    0-3 = x_min, x_max, y_min, y_max; each sorted by the rows' order.
    """

    collision: tuple[np.ndarray, np.ndarray]
    connectivity: tuple[np.ndarray, np.ndarray]
    obstacle: tuple[np.ndarray, np.ndarray]
    boundary: tuple[np.ndarray, np.ndarray]


class SparseRows(NamedTuple):
    """Selected rows of a barrier, each with the (at most two) agents it depends on."""

    #: ``(m,)`` each row's index among all the barrier's rows (its label, kind and margin).
    index: np.ndarray
    #: ``(m,)`` the rows' values.
    h: np.ndarray
    #: ``(m, 2)`` the agents of each row; a row of one agent repeats it in the second slot.
    agents: np.ndarray
    #: ``(m, 2, 3)`` ``dh/dx`` of each slot's agent (zero in a repeated slot).
    dh: np.ndarray


def lookahead_points(state: np.ndarray, l_m: float) -> np.ndarray:
    """The points ``l_m`` ahead of each agent, ``(..., N, 2)``."""
    th = state[..., 2]
    return state[..., :2] + l_m * np.stack([np.cos(th), np.sin(th)], axis=-1)


class LookaheadBarriers:
    """The safe zone's constraints as barriers on look-ahead points (see module doc)."""

    def __init__(self, zone: ZoneSpec, lookahead_m: float = 0.05) -> None:
        if lookahead_m < 0.0:
            raise ValueError(f"lookahead_m must be >= 0, got {lookahead_m}")
        self.l = float(lookahead_m)
        n = zone.n_agents
        self.n_agents = n
        pi, pj = pair_indices(n)
        self._pi, self._pj = pi, pj
        d_min, d_max = zone.min_separation_m, zone.max_separation_m
        self._coll = d_min + 2 * self.l if d_min is not None and n > 1 else None
        self._conn = d_max - 2 * self.l if d_max is not None and n > 1 else None
        if zone.clearance_m is not None and zone.obstacles:
            self._centres = np.array([o.centre for o in zone.obstacles], dtype=float)
            self._keep = np.array([o.radius_m for o in zone.obstacles]) + zone.clearance_m
            self._keep = self._keep + self.l
        else:
            self._centres = np.zeros((0, 2))
            self._keep = np.zeros(0)
        ws = zone.workspace
        if zone.boundary_margin_m is not None:
            s = zone.boundary_margin_m + self.l
            self._walls = np.array([ws.x[0] + s, ws.x[1] - s, ws.y[0] + s, ws.y[1] - s])
        else:
            self._walls = None
        labels: list[str] = []
        rows: list[list[int]] = []
        for kind, on in (("collision", self._coll), ("connectivity", self._conn)):
            if on is not None:
                for i, j in zip(pi, pj):
                    labels.append(f"{kind}:{i}-{j}")
                    rows.append([i, j])
        for i in range(n):
            for k in range(len(self._keep)):
                labels.append(f"obstacle:{i}-{k}")
                rows.append([i])
        if self._walls is not None:
            for i in range(n):
                for side in ("x_min", "x_max", "y_min", "y_max"):
                    labels.append(f"boundary:{i}-{side}")
                    rows.append([i])
        self.labels = tuple(labels)
        self.n_rows = len(labels)
        n_pairs = len(pi)
        # Where each kind's rows start among all rows.
        self.n_pairs = n_pairs
        self._start_conn = n_pairs if self._coll is not None else 0
        self._start_obst = self._start_conn + (n_pairs if self._conn is not None else 0)
        self._start_wall = self._start_obst + n * len(self._keep)
        self.pattern = np.zeros((self.n_rows, n), bool)
        for r, agents in enumerate(rows):
            self.pattern[r, agents] = True
        self.kinds = tuple(label.split(":")[0] for label in labels)
        # The agents, obstacles and walls of the one-agent rows, in row order (evaluate_batch).
        self._obst_rows = (
            np.repeat(np.arange(n), len(self._keep)),
            np.tile(np.arange(len(self._keep)), n),
        )
        side = np.tile(np.arange(4), n)
        self._wall_rows = (
            np.repeat(np.arange(n), 4),
            side,
            side // 2,
            np.where(side % 2 == 0, 1.0, -1.0),
        )

    def evaluate(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values ``(m,)`` and Jacobians ``(m, N, 3)`` of every row at ``state`` ``(N, 3)``."""
        state = np.asarray(state, dtype=float)
        n = self.n_agents
        th = state[:, 2]
        q = lookahead_points(state, self.l)
        # d p~ / d theta, per agent
        dq_dth = self.l * np.stack([-np.sin(th), np.cos(th)], axis=-1)
        hs: list[np.ndarray] = []
        jac: list[np.ndarray] = []

        def grad_rows(dh_dq: np.ndarray, agents: np.ndarray) -> np.ndarray:
            """Jacobian rows from dh/dp~ of one agent per row."""
            out = np.zeros((len(agents), n, 3))
            r = np.arange(len(agents))
            out[r, agents, :2] = dh_dq
            out[r, agents, 2] = np.einsum("rk,rk->r", dh_dq, dq_dth[agents])
            return out

        if self._coll is not None or self._conn is not None:
            diff = q[self._pi] - q[self._pj]
            dist = np.linalg.norm(diff, axis=-1)
            unit = diff / np.maximum(dist, 1e-12)[:, None]
            for bound, sign in ((self._coll, 1.0), (self._conn, -1.0)):
                if bound is None:
                    continue
                hs.append(sign * (dist - bound))
                jac.append(grad_rows(sign * unit, self._pi) + grad_rows(-sign * unit, self._pj))
        if len(self._keep):
            agents = np.repeat(np.arange(n), len(self._keep))
            obst = np.tile(np.arange(len(self._keep)), n)
            diff = q[agents] - self._centres[obst]
            dist = np.linalg.norm(diff, axis=-1)
            hs.append(dist - self._keep[obst])
            jac.append(grad_rows(diff / np.maximum(dist, 1e-12)[:, None], agents))
        if self._walls is not None:
            w = self._walls
            agents = np.repeat(np.arange(n), 4)
            qa = q[agents]
            side = np.tile(np.arange(4), n)
            axis = side // 2  # 0: x walls, 1: y walls
            sign = np.where(side % 2 == 0, 1.0, -1.0)  # min walls: q - w; max walls: w - q
            hs.append(sign * (qa[np.arange(len(agents)), axis] - w[side]))
            g = np.zeros((len(agents), 2))
            g[np.arange(len(agents)), axis] = sign
            jac.append(grad_rows(g, agents))
        if not hs:
            return np.zeros(0), np.zeros((0, n, 3))
        return np.concatenate(hs), np.concatenate(jac)

    def evaluate_batch(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`evaluate` of E joint states ``(E, N, 3)``, vectorised: values ``(E, m)`` and
        Jacobians ``(E, m, N, 3)`` (tested against :meth:`evaluate`)."""
        states = np.asarray(states, dtype=float)
        n_envs, n = states.shape[0], self.n_agents
        th = states[..., 2]
        c, s = np.cos(th), np.sin(th)
        q = states[..., :2] + self.l * np.stack([c, s], axis=-1)  # (E, N, 2)
        dq_dth = self.l * np.stack([-s, c], axis=-1)
        h = np.empty((n_envs, self.n_rows))
        dh = np.zeros((n_envs, self.n_rows, n, 3))

        def put(start: int, dh_dq: np.ndarray, agents: np.ndarray, sign: float = 1.0) -> None:
            """Jacobians of rows ``start, start + 1, ...`` (one agent each) from dh/dp~
            ``(E, r, 2)``."""
            r = start + np.arange(len(agents))
            dh[:, r, agents, :2] = sign * dh_dq
            dh[:, r, agents, 2] = sign * np.einsum("erk,erk->er", dh_dq, dq_dth[:, agents])

        if self._coll is not None or self._conn is not None:
            diff = q[:, self._pi] - q[:, self._pj]
            dist = np.linalg.norm(diff, axis=-1)
            unit = diff / np.maximum(dist, 1e-12)[..., None]
            for bound, sign, start in ((self._coll, 1.0, 0), (self._conn, -1.0, self._start_conn)):
                if bound is None:
                    continue
                h[:, start : start + self.n_pairs] = sign * (dist - bound)
                put(start, unit, self._pi, sign)
                put(start, unit, self._pj, -sign)
        if len(self._keep):
            agents, obst = self._obst_rows
            diff = q[:, agents] - self._centres[obst]
            dist = np.linalg.norm(diff, axis=-1)
            h[:, self._start_obst : self._start_wall] = dist - self._keep[obst]
            put(self._start_obst, diff / np.maximum(dist, 1e-12)[..., None], agents)
        if self._walls is not None:
            agents, side, axis, sign = self._wall_rows
            h[:, self._start_wall :] = sign * (q[:, agents, axis] - self._walls[side])
            # A wall row's dh/dp~ is +-1 along its axis: its Jacobian entries directly.
            r = self._start_wall + np.arange(len(agents))
            dh[:, r, agents, axis] = sign
            dh[:, r, agents, 2] = sign * dq_dth[:, agents, axis]
        return h, dh

    # -- sparse rows -------------------------------------------------------------------------

    @property
    def collision_distance_m(self) -> float | None:
        """Look-ahead point distance below which a collision row is negative (None: no rows)."""
        return self._coll

    @property
    def connectivity_distance_m(self) -> float | None:
        """Look-ahead point distance above which a connectivity row is negative (None: none)."""
        return self._conn

    @property
    def n_obstacles(self) -> int:
        """Obstacles with rows (per agent)."""
        return len(self._keep)

    @property
    def has_boundary(self) -> bool:
        """Whether there are boundary rows (four per agent)."""
        return self._walls is not None

    def select(
        self,
        collision: tuple[np.ndarray, np.ndarray] | None = None,
        connectivity: tuple[np.ndarray, np.ndarray] | None = None,
        obstacle: tuple[np.ndarray, np.ndarray] | None = None,
        boundary: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> RowSelection:
        """A :class:`RowSelection`; a kind left out selects none of its rows."""
        none = (np.zeros(0, np.intp), np.zeros(0, np.intp))

        def arrays(sel: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
            if sel is None:
                return none
            return np.asarray(sel[0], np.intp), np.asarray(sel[1], np.intp)

        return RowSelection(
            arrays(collision), arrays(connectivity), arrays(obstacle), arrays(boundary)
        )

    def unary_values(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values of the one-agent rows at look-ahead points ``q`` ``(N, 2)``: obstacles
        ``(N, K)`` and boundary ``(N, 4)`` (sides x_min, x_max, y_min, y_max; ``(N, 0)`` if off)."""
        if len(self._keep):
            obst = np.linalg.norm(q[:, None, :] - self._centres, axis=-1) - self._keep
        else:
            obst = np.zeros((len(q), 0))
        if self._walls is None:
            return obst, np.zeros((len(q), 0))
        w = self._walls
        walls = np.stack([q[:, 0] - w[0], w[1] - q[:, 0], q[:, 1] - w[2], w[3] - q[:, 1]], axis=1)
        return obst, walls

    def row_index(self, sel: RowSelection) -> np.ndarray:
        """The selected rows' indices among all rows, in order."""
        n = self.n_agents
        parts = []
        if self._coll is not None:
            parts.append(pair_positions(*sel.collision, n))
        if self._conn is not None:
            parts.append(self._start_conn + pair_positions(*sel.connectivity, n))
        k = len(self._keep)
        agent, obst = sel.obstacle
        parts.append(self._start_obst + agent * k + obst)
        agent, side = sel.boundary
        parts.append(self._start_wall + 4 * agent + side)
        return np.concatenate(parts).astype(np.intp)

    def plan(self, sel: RowSelection) -> RowPlan:
        """The selected rows, ready to be evaluated at any state (:class:`RowPlan`)."""
        return RowPlan(self, sel)

    def evaluate_rows(self, state: np.ndarray, sel: RowSelection) -> SparseRows:
        """The selected rows at ``state`` ``(N, 3)`` (``self.plan(sel).evaluate(state)``)."""
        return self.plan(sel).evaluate(state)


class RowPlan:
    """Selected rows of :class:`LookaheadBarriers`, with everything that does not depend on the
    state worked out once: :meth:`evaluate` costs a few array operations on the selected rows,
    and equals the same rows of :meth:`LookaheadBarriers.evaluate` (tested).

    Collision, connectivity and obstacle rows are distance rows, ``sign (|q_a - t| - bound)``
    with ``t`` the other agent's look-ahead point or the obstacle's centre; boundary rows are
    half-planes, ``sign (q_a[axis] - wall)``, with a constant gradient.
    """

    def __init__(self, barrier: LookaheadBarriers, sel: RowSelection) -> None:
        self.l = barrier.l
        self.index = barrier.row_index(sel)
        ci, cj = sel.collision if barrier.collision_distance_m is not None else (_NONE, _NONE)
        ni, nj = sel.connectivity if barrier.connectivity_distance_m is not None else (_NONE, _NONE)
        oa, ok = sel.obstacle
        wa, ws = sel.boundary
        n_pair = len(ci) + len(ni)
        n_dist = n_pair + len(oa)
        self.m = n_dist + len(wa)
        first = np.concatenate([ci, ni, oa, wa]).astype(np.intp)
        second = np.concatenate([cj, nj, oa, wa]).astype(np.intp)
        self.agents = np.stack([first, second], axis=1)
        self._n_pair, self._n_dist = n_pair, n_dist
        self._a = first[:n_dist]
        self._b = second[:n_pair]
        self._sign = np.concatenate([np.ones(len(ci)), -np.ones(len(ni)), np.ones(len(oa))])
        self._bound = np.concatenate(
            [
                np.full(len(ci), barrier.collision_distance_m or 0.0),
                np.full(len(ni), barrier.connectivity_distance_m or 0.0),
                barrier._keep[ok],
            ]
        )
        self._target = np.zeros((n_dist, 2))
        self._target[n_pair:] = barrier._centres[ok]
        self._wall_agent = wa
        self._wall_axis = ws // 2
        self._wall_sign = np.where(ws % 2 == 0, 1.0, -1.0)
        self._wall = barrier._walls[ws] if len(wa) else np.zeros(0)
        self._dh_dq = np.zeros((self.m, 2, 2))  # the boundary rows' constant part stays
        self._dh_dq[n_dist + np.arange(len(wa)), 0, self._wall_axis] = self._wall_sign

    def evaluate(self, state: np.ndarray) -> SparseRows:
        """The rows at ``state`` ``(N, 3)``."""
        state = np.asarray(state, dtype=float)
        c, s = np.cos(state[:, 2]), np.sin(state[:, 2])
        q = np.empty((len(state), 2))
        q[:, 0] = state[:, 0] + self.l * c
        q[:, 1] = state[:, 1] + self.l * s
        h = np.empty(self.m)
        dh_dq = self._dh_dq.copy()
        p, d = self._n_pair, self._n_dist
        if d:
            target = self._target.copy()
            target[:p] = q[self._b]
            diff = q[self._a] - target
            dist = np.sqrt(diff[:, 0] ** 2 + diff[:, 1] ** 2)
            h[:d] = self._sign * (dist - self._bound)
            unit = diff * (self._sign / np.maximum(dist, 1e-12))[:, None]
            dh_dq[:d, 0] = unit
            dh_dq[:p, 1] = -unit[:p]
        if d < self.m:
            qa = q[self._wall_agent, self._wall_axis]
            h[d:] = self._wall_sign * (qa - self._wall)
        dh = np.empty((self.m, 2, 3))
        dh[..., :2] = dh_dq
        # d p~ / d theta = l (-sin, cos) per agent
        ag = self.agents
        dh[..., 2] = self.l * (c[ag] * dh_dq[..., 1] - s[ag] * dh_dq[..., 0])
        return SparseRows(self.index, h, self.agents, dh)


_NONE = np.zeros(0, np.intp)


def sampled_data_margin(
    zone: ZoneSpec, actions: Actions, dt_s: float, lookahead_m: float, delay_s: float = 0.0
) -> dict[str, float]:
    """The rate margin ``nu`` (m/s) per row kind that makes a sampled loop keep ``h >= 0``.

    The CBF condition ``dh/dt + alpha h >= 0`` holds at the sample; over the step ``dt_s`` (and
    ``delay_s`` of observation latency and actuation lag) the state moves and ``dh/dt`` drifts by
    at most ``a`` per second, where ``a`` bounds ``d/dt (grad h . g(x) u)`` for inputs within the
    action bounds (the derivation is in ``docs/safety-chain.md``). Imposing the condition with
    ``nu = a (dt / 2 + delay_s)`` added gives ``h_{k+1} >= (1 - alpha dt) h_k`` at every tick.
    """
    a = actions
    v_m = max(abs(a.v[0]), abs(a.v[1]))
    w_m = max(abs(a.omega[0]), abs(a.omega[1]))
    ahead = float(lookahead_m)
    dt = dt_s
    s_max = float(np.hypot(v_m, ahead * w_m))  # the fastest a look-ahead point moves, m/s
    turn = w_m * s_max  # the look-ahead point's acceleration bound, m/s^2
    accel = {"collision": 2.0 * turn, "obstacle": turn, "boundary": turn}
    d_max = zone.max_separation_m
    if d_max is not None and zone.n_agents > 1:
        # The pair's direction turns at |dq_rel| / r; rows that can reach h = 0 within a step
        # have r >= d_max - 2 l - 4 s_max dt.
        r_min = max(d_max - 2.0 * ahead - 4.0 * s_max * dt, 1e-3)
        accel["connectivity"] = 2.0 * turn + (2.0 * s_max) ** 2 / r_min
    return {kind: acc * (0.5 * dt + delay_s) for kind, acc in accel.items()}
