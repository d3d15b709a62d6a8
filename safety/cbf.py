"""The CBF-QP filter: the action closest to the proposal that satisfies every barrier.

For the joint state ``x`` and the reference ``u_ref`` (all agents together) it solves, with OSQP,

    min_u,s   sum_i w_v (v_i - v_ref,i)^2 + w_w (w_i - w_ref,i)^2 + rho * |s|^2
    s.t.      L_f h_j(x) + L_g h_j(x) u + alpha(h_j(x)) + s_j >= nu_j   for every barrier row j
              u_low <= u <= u_high,   s >= 0

where ``f`` and ``g`` come from :mod:`flightlab.dynamics` (the one model shared with the simulator
and the shield), ``nu_j`` is the sampled-data margin of the row (it keeps ``h >= 0`` at every tick
of a loop that holds each action for a period; :func:`safety.barriers.sampled_data_margin`), and
the weights ``w`` make both inputs dimensionless (1 / range^2). The slack
``s`` keeps the problem feasible when the barriers and the action bounds conflict; a solution
that needs it is reported with reason ``infeasible_relaxed`` (the shield downstream then decides),
and a solver failure with reason ``solver_failed`` and the defined fallback: every agent stops.

The reference is the proposal ``u_rl`` plus the circulation term below (zero when it is off).
The problem is set up once with the barrier's sparsity pattern (explicit entries, so OSQP's
``Ax`` update keeps its order) and updated every tick, warm started. When the proposal already
satisfies every row, no QP is solved and the action passes untouched.

**Sparse pairs.** :class:`CbfQpFilter` puts every row into the QP: with N agents, N (N - 1) / 2
pair rows, even for pairs metres apart. :class:`SparseCbfQpFilter` (the chain's default for the
analytic barrier, ``pairs: sparse``) puts in only the rows that can bind: a row whose ``h`` is
large enough holds for every admissible input, so leaving it out changes nothing (derivation in
``docs/safety-chain.md``, "Sparse pairs"; tested against this filter). Its rows grow with the
agents; it sets its QP up again when its list of rows changes.

**Circulation** (``circulation_gain > 0``) resolves the deadlocks of this QP. Agents pushing into
each other can reach an equilibrium where the smallest change of every proposal is to stop:
eight agents on a circle flying to their antipodes stop for good 0.56 m from its centre.
Wang, Ames & Egerstedt (*Safety barrier certificates for collisions-free multirobot systems*,
IEEE T-RO 2017) report such deadlocks and break them with small perturbations; Grover, Liu &
Sycara (*Deadlock analysis and resolution for multi-robot systems*, WAFR 2020) show they are
force equilibria on the boundary of the safe set. A symmetric perturbation needs a consistent
hand, the rule of the road (the right-hand rule of Zhou et al., *Fast, on-line collision
avoidance for dynamic vehicles using buffered Voronoi cells*, RA-L 2017), here clockwise like
the expert policy's own circulation: for every row that couples agents and that the proposal
breaks, each agent of the row gets, added to its reference, the part of its proposed look-ahead
velocity that runs into the row, turned 90 degrees clockwise about the neighbour (the row's
gradient rotated) and scaled by the gain, converted to ``(v, omega)`` through the look-ahead
point's Jacobian. Pairs then pass on a consistent side and a ring turns like a roundabout. An
agent that proposes to stop gets nothing, and rows of one agent (obstacles, the boundary) get
nothing. Only the objective changes: the constraints, and with them the safety guarantee, are
those of the plain QP.

Example::

    cbf = CbfQpFilter(LookaheadBarriers(mission.zone), mission.actions.low, mission.actions.high)
    out = cbf.filter(state, proposed)
    out.action, out.reason, out.details["solve_s"]
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from flightlab import dynamics
from safety.barriers import (
    Barrier,
    LookaheadBarriers,
    RowPlan,
    RowSelection,
    SparseRows,
    lookahead_points,
)
from safety.cbf_batch import BatchCbf
from safety.constraints import pair_indices
from safety.layers import PASS, BatchFiltered, Filtered
from safety.neighbours import pairs_beyond, pairs_within, smallest_reaching
from safety.qp import Qp


def class_k(kind: str, gain: float) -> Callable[[np.ndarray], np.ndarray]:
    """The extended class-K function ``alpha``: ``linear`` (gain * h) or ``cubic`` (gain * h^3)."""
    if kind == "linear":
        return lambda h: gain * h
    if kind == "cubic":
        return lambda h: gain * h**3
    raise ValueError(f"unknown class-K function {kind!r}; known: linear, cubic")


class _CbfQpLayer:
    """What both filters share: the scaled inputs, the counters, and the solve that turns a QP's
    outcome into a :class:`Filtered`."""

    name = "cbf"

    def _init_inputs(
        self,
        n: int,
        low: np.ndarray,
        high: np.ndarray,
        alpha: Callable[[np.ndarray], np.ndarray] | None,
        slack_weight: float,
        circulation_gain: float,
        lookahead_m: float | None,
    ) -> None:
        if circulation_gain < 0.0:
            raise ValueError(f"circulation_gain must be >= 0, got {circulation_gain}")
        if circulation_gain > 0.0 and not (lookahead_m and lookahead_m > 0.0):
            raise ValueError("circulation needs the barrier's look-ahead distance (> 0 m)")
        self.circulation_gain = float(circulation_gain)
        self.lookahead_m = float(lookahead_m or 0.0)
        self.alpha = alpha or class_k("linear", 2.0)
        self.slack_weight = float(slack_weight)
        self.n = n
        self.nu = 2 * n
        self.low = np.tile(np.asarray(low, float), n)
        self.high = np.tile(np.asarray(high, float), n)
        # The QP runs in scaled inputs z = u / range, so both inputs weigh alike and the
        # objective's Hessian is 2 I (better conditioned for OSQP than raw m/s and rad/s).
        self.scale = np.maximum(self.high - self.low, 1e-9)
        self.solves = 0
        self.failures = 0
        self.relaxed = 0

    def reset(self) -> None:
        """Counters stay; there is no per-episode state beyond OSQP's warm start."""

    def filter_batch(self, states: np.ndarray, actions: np.ndarray) -> BatchFiltered:
        """:meth:`filter` for each of E environments, states ``(E, N, 3)`` and proposals
        ``(E, N, 2)``, with every row of the barrier in one block QP (``safety/cbf_batch.py``)."""
        if getattr(self, "_batch", None) is None:
            self._batch = BatchCbf(self)
        return self._batch.filter(states, actions)

    def _checked_input(
        self, state: np.ndarray, action: np.ndarray
    ) -> tuple[np.ndarray, Filtered | None]:
        """The clipped proposal ``(2N,)``, or the stop to return for a non-finite input."""
        raw = np.asarray(action, float).reshape(-1)
        if not np.all(np.isfinite(raw)) or not np.all(np.isfinite(state)):
            # Never hand NaN to OSQP: its warm start would carry it into every later solve.
            stop = np.zeros((self.n, 2))
            return raw, Filtered(stop, "non_finite_input", {"moved": float("nan"), "solve_s": 0.0})
        return raw, None

    def _passed(self, raw: np.ndarray, u_rl: np.ndarray, h_min: float, extra: dict) -> Filtered:
        moved = float(np.linalg.norm(u_rl - raw))
        reason = PASS if moved == 0.0 else "clipped"
        details = {"moved": moved, "solve_s": 0.0, "h_min": h_min, "slack_max": 0.0, **extra}
        return Filtered(u_rl.reshape(self.n, 2), reason, details)

    def _solve(
        self,
        hard: Qp,
        soft: Callable[[], Qp],
        values: np.ndarray,
        u_rl: np.ndarray,
        u_ref: np.ndarray,
        b: np.ndarray,
        holds: Callable[[np.ndarray], bool],
        h_min: float,
        extra: dict,
    ) -> Filtered:
        """Solve the hard QP, the relaxed one (``soft()``) if that fails; the filtered action.

        ``values`` are the rows' structural entries in scaled inputs, ``holds(u)`` says whether
        ``u`` ``(2N,)`` keeps every row (to the tolerance that accepts an inaccurate solve).
        """
        q_u = -2.0 * u_ref / self.scale
        t1 = time.perf_counter()
        res = hard.solve(values, q_u, b)
        reason = "filtered"
        slack_max = 0.0
        status = res.info.status_val
        if status == 2 and not holds(res.x[: self.nu] * self.scale):
            status = -1  # "solved inaccurate" that breaks a row: not good enough
        relaxed = None
        if status != 1 and status != 2:
            # 3/4: primal infeasible (a real conflict); anything else: the hard solve failed.
            reason = "infeasible_relaxed" if status in (3, 4) else "hard_failed_relaxed"
            hard.reset_warm_start()
            relaxed = soft()
            res = relaxed.solve(values, q_u, b)
            if res.info.status_val in (1, 2):
                slack_max = float(res.x[self.nu :].max() * relaxed.slack_scale)
        solve_s = time.perf_counter() - t1
        self.solves += 1
        if res.info.status_val not in (1, 2):
            self.failures += 1
            if relaxed is not None:
                relaxed.reset_warm_start()
            details = {
                "moved": float(np.linalg.norm(u_rl)),
                "solve_s": solve_s,
                "h_min": h_min,
                "status": float(res.info.status_val),
                **extra,
            }
            return Filtered(np.zeros((self.n, 2)), "solver_failed", details)
        self.relaxed += reason != "filtered"
        u = np.clip(res.x[: self.nu] * self.scale, self.low, self.high)
        details = {
            "moved": float(np.linalg.norm(u - u_rl)),
            "solve_s": solve_s,
            "h_min": h_min,
            "slack_max": slack_max,
            "iters": float(res.info.iter),
            "circulation": float(np.linalg.norm(u_ref - u_rl)),
            **extra,
        }
        return Filtered(u.reshape(self.n, 2), reason, details)


def _look_ahead_velocities(state: np.ndarray, u: np.ndarray, l_m: float) -> tuple[np.ndarray, ...]:
    """Heading and side unit vectors ``(N, 2)`` and the look-ahead velocities of ``u``."""
    th = state[:, 2]
    head = np.stack([np.cos(th), np.sin(th)], axis=-1)  # (N, 2)
    side = np.stack([-np.sin(th), np.cos(th)], axis=-1)
    ua = u.reshape(len(state), 2)
    return head, side, ua[:, :1] * head + l_m * ua[:, 1:] * side


def _to_inputs(bias: np.ndarray, head: np.ndarray, side: np.ndarray, l_m: float) -> np.ndarray:
    """A look-ahead velocity ``(N, 2)`` as ``(v, omega)`` ``(2N,)``."""
    du = np.stack([np.sum(bias * head, -1), np.sum(bias * side, -1) / l_m], axis=-1)
    return du.reshape(-1)


class CbfQpFilter(_CbfQpLayer):
    """A safety layer enforcing ``L_f h + L_g h u + alpha(h) >= 0`` for every row of a barrier.

    The hard-constrained QP is solved first; only if OSQP finds it infeasible (or fails) is the
    slack-relaxed QP solved, so ``infeasible_relaxed`` means a real conflict, not a trade-off.
    With ``f = 0`` (unicycles) stopping satisfies every row with ``alpha(h) >= nu``, so the hard
    QP can be infeasible only within ``nu / alpha`` of a row's boundary (1-3 cm at the
    shipped missions' margins) or outside it. The slack weight is in units of the scaled inputs
    (action / range): 100 makes a row's violation by 0.1 cost as much as a full-range change of
    one input. OSQP's ADMM converged in about 500 iterations at 1e2 and needed over 10^4 at 1e4
    (measured on the toy infeasible problem of ``tests/test_cbf.py``), hence the default.

    ``circulation_gain`` (dimensionless, 0: off, the plain minimal-change QP) turns on the
    circulation of the module docstring; it needs the barrier's look-ahead distance
    ``lookahead_m`` (m) to turn a look-ahead velocity into ``(v, omega)``.

    This filter puts every row of the barrier into the QP, set up once (dense pairs: every pair
    of agents is a row). :class:`SparseCbfQpFilter` solves the same problem with only the rows
    that can bind.
    """

    def __init__(
        self,
        barrier: Barrier,
        low: np.ndarray,
        high: np.ndarray,
        alpha: Callable[[np.ndarray], np.ndarray] | None = None,
        slack_weight: float = 100.0,
        circulation_gain: float = 0.0,
        lookahead_m: float | None = None,
        margin: np.ndarray | None = None,
    ) -> None:
        """``margin`` ``(m,)``: a rate, m/s, added to each row's right-hand side (the
        sampled-data margin of :func:`safety.barriers.sampled_data_margin`; default none)."""
        m, n = barrier.pattern.shape
        self._init_inputs(n, low, high, alpha, slack_weight, circulation_gain, lookahead_m)
        self.barrier = barrier
        self.margin = np.zeros(m) if margin is None else np.asarray(margin, float).reshape(m)
        self.m = m
        ones = np.ones(self.nu)
        rows, cols = [], []
        for j in range(m):
            for i in np.flatnonzero(barrier.pattern[j]):
                rows += [j, j]
                cols += [2 * i, 2 * i + 1]
        self._rows = np.array(rows, dtype=int)
        self._cols = np.array(cols, dtype=int)
        # Rows that couple agents (pairs): the ones circulation acts on.
        self._coupling = barrier.pattern.sum(axis=1) >= 2
        zl, zh = self.low / self.scale, self.high / self.scale
        self._hard = Qp(self._rows, self._cols, m, ones, zl, zh, None)
        self._soft = Qp(self._rows, self._cols, m, ones, zl, zh, slack_weight)

    def constraint_rows(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(h, Lg (m, 2N), b)`` at ``state``: the CBF rows read ``Lg u >= b``."""
        h, _, lg, b = self._rows_at(state)
        return h, lg, b

    def _rows_at(self, state: np.ndarray) -> tuple[np.ndarray, ...]:
        h, dh = self.barrier.evaluate(state)
        lg = np.einsum("mnk,nkj->mnj", dh, dynamics.g(state)).reshape(len(h), self.nu)
        lf = np.einsum("mnk,nk->m", dh, dynamics.f(state))
        return h, dh, lg, -self.alpha(h) - lf + self.margin

    def circulation(
        self, state: np.ndarray, dh: np.ndarray, broken: np.ndarray, u: np.ndarray
    ) -> np.ndarray:
        """The circulation term ``(2N,)`` added to the reference ``u`` ``(2N,)`` (module doc).

        ``dh`` ``(m, N, 3)`` are the rows' Jacobians and ``broken`` ``(m,)`` the rows ``u``
        breaks; rows of one agent (obstacles, the boundary) get none.
        """
        rows = broken & self._coupling
        if self.circulation_gain == 0.0 or not rows.any():
            return np.zeros(self.nu)
        l_m = self.lookahead_m
        head, side, pdot = _look_ahead_velocities(state, u, l_m)
        grad = dh[rows, :, :2]  # (r, N, 2): d h / d p~ of each agent of each row
        norm = np.linalg.norm(grad, axis=-1, keepdims=True)
        unit = np.divide(grad, norm, out=np.zeros_like(grad), where=norm > 1e-12)
        into = np.maximum(-np.einsum("rnk,nk->rn", unit, pdot), 0.0)  # speed into the row
        tangent = np.stack([unit[..., 1], -unit[..., 0]], axis=-1)  # clockwise about the other
        bias = self.circulation_gain * np.einsum("rn,rnk->nk", into, tangent)  # (N, 2), m/s
        return _to_inputs(bias, head, side, l_m)

    def filter(self, state: np.ndarray, action: np.ndarray) -> Filtered:
        """The filtered action ``(N, 2)`` and why it differs from ``action``."""
        raw, bad = self._checked_input(state, action)
        if bad is not None:
            return bad
        u_rl = np.clip(raw, self.low, self.high)
        h, dh, lg, b = self._rows_at(state)
        if not (np.all(np.isfinite(lg)) and np.all(np.isfinite(b))):
            stop = np.zeros((self.n, 2))
            details = {"moved": float(np.linalg.norm(u_rl)), "solve_s": 0.0}
            return Filtered(stop, "non_finite_barrier", details)
        h_min = float(h.min()) if len(h) else float("inf")
        broken = lg @ u_rl < b
        if self.m == 0 or not broken.any():
            return self._passed(raw, u_rl, h_min, {})
        u_ref = np.clip(u_rl + self.circulation(state, dh, broken, u_rl), self.low, self.high)
        values = lg[self._rows, self._cols] * self.scale[self._cols]
        return self._solve(
            self._hard,
            lambda: self._soft,
            values,
            u_rl,
            u_ref,
            b,
            lambda u: self._rows_hold(lg, u, b),
            h_min,
            {},
        )

    @staticmethod
    def _rows_hold(lg: np.ndarray, u: np.ndarray, b: np.ndarray, tol: float = 1e-3) -> bool:
        return bool(np.all(lg @ u >= b - tol))


#: A sparse filter's QP holds at most ``2 need + SPARE_ROWS`` rows (``need``: the rows that can
#: bind): a list of rows shrinks once it has grown stale, and a barrier of at most SPARE_ROWS
#: rows (the shipped two-agent missions) is one fixed set, set up once.
SPARE_ROWS = 16


class _RowSetQp:
    """The QPs of one set of rows: the hard one, the relaxed one (set up on first need) and
    where each row's ``Lg`` entries go (``(row, slot, input)`` per structural entry)."""

    def __init__(self, agents: np.ndarray, low: np.ndarray, high: np.ndarray, slack: float):
        m = len(agents)
        # A row's second slot is a column of its own only for a pair (a row of one agent
        # repeats the agent there, with a zero gradient).
        used = np.ones((m, 2), bool)
        used[:, 1] = agents[:, 1] != agents[:, 0]
        r, s = np.nonzero(used)
        self.e_row = np.repeat(r, 2)
        self.e_slot = np.repeat(s, 2)
        self.e_in = np.tile([0, 1], len(r))
        self.cols = 2 * agents[self.e_row, self.e_slot] + self.e_in
        self._args = (self.e_row, self.cols, m, np.ones(len(low)), low, high)
        self._slack = slack
        self.hard = Qp(*self._args, None)
        self._soft: Qp | None = None

    def soft(self) -> Qp:
        """The relaxed QP of these rows (set up now if it is the first time)."""
        if self._soft is None:
            self._soft = Qp(*self._args, self._slack)
        return self._soft


class SparseCbfQpFilter(_CbfQpLayer):
    """The CBF-QP filter of :class:`CbfQpFilter` on :class:`~safety.barriers.LookaheadBarriers`,
    with only the rows that can bind in the QP (``docs/safety-chain.md``, "Sparse pairs").

    A row ``Lg u >= b`` with ``b = -alpha(h) + nu`` holds for every admissible input once
    ``alpha(h) >= rate + nu``, where ``rate`` bounds how fast the row's look-ahead points can
    close in (``s`` for a row of one agent, ``2 s`` for a pair, ``s = hypot(v_max, l w_max)``):
    such a row excludes no input, and leaving it out of the QP changes neither its solution
    nor whether the proposal passes. With ``h*`` the smallest ``h`` where that holds, a
    collision row can bind only for look-ahead points closer than ``d_min + 2 l + h*``, a
    connectivity row only for points farther apart than ``d_max - 2 l - h*``, an obstacle or
    boundary row only within ``h*`` of its boundary.

    Every tick finds the rows that can bind (pairs with a k-d tree, ``safety/neighbours.py``)
    and checks that the QP's list of rows holds them all. If one is missing, or the list holds
    more than ``2 need + SPARE_ROWS`` rows, the list is rebuilt with each radius widened by
    ``skin_m`` (m), so that it lasts while the agents move; a barrier that fits under that cap
    takes all its rows. The list is a superset of the rows that can bind at every tick,
    whatever the skin: the skin only sets how often it changes. OSQP needs a fixed sparsity
    pattern per set-up, so a new list gets a new QP, set up when a tick first needs to solve it
    (0.5-1 ms; about 30 set-ups per 800 ticks of the ring flights of ``bench/bench_scaling.py``,
    from 16 to 64 agents).

    ``margin`` ``(m,)`` is per row of the whole barrier, as for :class:`CbfQpFilter`. The
    details add ``rows`` (the rows in the QP this tick) and ``setup_s`` (the time this tick
    spent setting up QPs, s); ``h_min`` is the smallest ``h`` of the rows in the QP (rows left
    out have ``h >= h*`` of their kind, so it is the barrier's minimum whenever it is below).
    """

    def __init__(
        self,
        barrier: LookaheadBarriers,
        low: np.ndarray,
        high: np.ndarray,
        alpha: Callable[[np.ndarray], np.ndarray] | None = None,
        slack_weight: float = 100.0,
        circulation_gain: float = 0.0,
        lookahead_m: float | None = None,
        margin: np.ndarray | None = None,
        skin_m: float = 0.2,
    ) -> None:
        if skin_m < 0.0:
            raise ValueError(f"skin_m must be >= 0, got {skin_m}")
        n = barrier.n_agents
        self._init_inputs(n, low, high, alpha, slack_weight, circulation_gain, lookahead_m)
        self.barrier = barrier
        m = barrier.n_rows
        self.margin = np.zeros(m) if margin is None else np.asarray(margin, float).reshape(m)
        self.skin_m = float(skin_m)
        self.h_star = self._thresholds()
        self.radius_collision_m = (
            barrier.collision_distance_m + self.h_star["collision"]
            if barrier.collision_distance_m is not None
            else None
        )
        self.radius_connectivity_m = (
            barrier.connectivity_distance_m - self.h_star["connectivity"]
            if barrier.connectivity_distance_m is not None
            else None
        )
        self._zl, self._zh = self.low / self.scale, self.high / self.scale
        self._plan: RowPlan | None = None  # the rows in the QP ...
        self._listed = np.zeros(m, bool)  # ... marked among all rows
        self._every: RowPlan | None = None  # all rows, once needed
        self._qp_now: _RowSetQp | None = None  # the QPs of the rows, once a tick has needed them
        #: Rebuilds of the row list and set-ups of a QP (since construction).
        self.rebuilds = 0
        self.setups = 0

    def _thresholds(self) -> dict[str, float]:
        """``h*`` per row kind: the smallest h at which ``alpha(h) >= rate + nu``."""
        b = self.barrier
        lo, hi = self.low[:2], self.high[:2]
        v_m = max(abs(lo[0]), abs(hi[0]))
        w_m = max(abs(lo[1]), abs(hi[1]))
        s_max = float(np.hypot(v_m, b.l * w_m))  # the fastest a look-ahead point moves, m/s
        kinds = np.array(b.kinds)
        out = {}
        for kind, rate in (
            ("collision", 2.0 * s_max),
            ("connectivity", 2.0 * s_max),
            ("obstacle", s_max),
            ("boundary", s_max),
        ):
            nu = self.margin[kinds == kind]
            out[kind] = smallest_reaching(self.alpha, rate + (float(nu.max()) if len(nu) else 0.0))
        return out

    def select(self, q: np.ndarray, widen_m: float = 0.0) -> RowSelection:
        """The rows that can bind at look-ahead points ``q`` ``(N, 2)``, each kind's radius
        widened by ``widen_m`` (a pair's distance and a one-agent row's value may change by that
        much before the selection must be renewed)."""
        b = self.barrier
        coll = conn = None
        if self.radius_collision_m is not None:
            coll = pairs_within(q, self.radius_collision_m + widen_m)
        if self.radius_connectivity_m is not None:
            conn = pairs_beyond(q, self.radius_connectivity_m - widen_m)
        obst_h, wall_h = b.unary_values(q)
        obst = np.nonzero(obst_h < self.h_star["obstacle"] + widen_m)
        wall = np.nonzero(wall_h < self.h_star["boundary"] + widen_m)
        return b.select(coll, conn, obst, wall)

    def _active(self, q: np.ndarray) -> RowPlan:
        """The rows in the QP at look-ahead points ``q``: the list of the last rebuild, rebuilt
        when a row that can bind now is missing from it, or when it holds more than
        ``2 need + SPARE_ROWS`` rows (``need``: the rows that can bind now)."""
        b = self.barrier
        if self._plan is not None and b.n_rows <= SPARE_ROWS:
            return self._plan  # all rows, for good: the cap is never below them
        need = b.row_index(self.select(q))
        cap = 2 * len(need) + SPARE_ROWS
        plan = self._plan
        if plan is None or plan.m > cap or not self._listed[need].all():
            if b.n_rows <= cap:
                new = self._every_plan()  # all rows fit: one fixed set, until they do not
            else:
                new = b.plan(self.select(q, self.skin_m))
            self.rebuilds += 1
            if plan is None or not np.array_equal(new.index, plan.index):
                self._listed[:] = False
                self._listed[new.index] = True
                self._qp_now = None  # new rows: a new QP (kept if the rows came out the same)
            self._plan = plan = new
        return plan

    def _every_plan(self) -> RowPlan:
        if self._every is None:
            n, b = self.n, self.barrier
            every = pair_indices(n)
            k = b.n_obstacles
            self._every = b.plan(
                b.select(
                    every,
                    every,
                    (np.repeat(np.arange(n), k), np.tile(np.arange(k), n)),
                    (np.repeat(np.arange(n), 4), np.tile(np.arange(4), n))
                    if b.has_boundary
                    else None,
                )
            )
        return self._every

    def _qp(self, agents: np.ndarray) -> tuple[_RowSetQp, float]:
        """The set-up QPs of the current rows (set up now if the rows changed) and the set-up s."""
        if self._qp_now is not None:
            return self._qp_now, 0.0
        t0 = time.perf_counter()
        self._qp_now = _RowSetQp(agents, self._zl, self._zh, self.slack_weight)
        self.setups += 1
        return self._qp_now, time.perf_counter() - t0

    def active_rows(self, state: np.ndarray) -> tuple[SparseRows, np.ndarray, np.ndarray]:
        """``(rows, Lg (m, 2, 2), b (m,))`` of the rows in the QP at ``state``: row ``r`` reads
        ``sum_s Lg[r, s] . u[agents[r, s]] >= b[r]`` (a repeated slot has ``Lg = 0``)."""
        state = np.asarray(state, float)
        rows = self._active(lookahead_points(state, self.barrier.l)).evaluate(state)
        g = dynamics.g(state)[rows.agents]  # (m, 2, 3, 2)
        lg = np.einsum("rsk,rskj->rsj", rows.dh, g)
        lf = np.einsum("rsk,rsk->r", rows.dh, dynamics.f(state)[rows.agents])
        b = -self.alpha(rows.h) - lf + self.margin[rows.index]
        return rows, lg, b

    def circulation(
        self, state: np.ndarray, rows: SparseRows, broken: np.ndarray, u: np.ndarray
    ) -> np.ndarray:
        """The circulation term ``(2N,)`` of :meth:`CbfQpFilter.circulation`, from the rows in
        the QP (a pair's row has the gradients of its two agents only; the others are zero)."""
        pairs = broken & (rows.agents[:, 0] != rows.agents[:, 1])
        if self.circulation_gain == 0.0 or not pairs.any():
            return np.zeros(self.nu)
        l_m = self.lookahead_m
        head, side, pdot = _look_ahead_velocities(state, u, l_m)
        agents = rows.agents[pairs]  # (r, 2)
        grad = rows.dh[pairs, :, :2]  # (r, 2, 2)
        norm = np.linalg.norm(grad, axis=-1, keepdims=True)
        unit = np.divide(grad, norm, out=np.zeros_like(grad), where=norm > 1e-12)
        into = np.maximum(-np.einsum("rak,rak->ra", unit, pdot[agents]), 0.0)
        tangent = np.stack([unit[..., 1], -unit[..., 0]], axis=-1)
        bias = np.zeros((self.n, 2))
        np.add.at(bias, agents, self.circulation_gain * into[..., None] * tangent)
        return _to_inputs(bias, head, side, l_m)

    def filter(self, state: np.ndarray, action: np.ndarray) -> Filtered:
        """The filtered action ``(N, 2)`` and why it differs from ``action``."""
        raw, bad = self._checked_input(state, action)
        if bad is not None:
            return bad
        u_rl = np.clip(raw, self.low, self.high)
        rows, lg, b = self.active_rows(state)
        m = len(b)
        if not (np.all(np.isfinite(lg)) and np.all(np.isfinite(b))):
            stop = np.zeros((self.n, 2))
            details = {"moved": float(np.linalg.norm(u_rl)), "solve_s": 0.0, "rows": float(m)}
            return Filtered(stop, "non_finite_barrier", details)
        h_min = float(rows.h.min()) if m else float("inf")

        def lhs(u: np.ndarray) -> np.ndarray:
            return np.einsum("rsj,rsj->r", lg, u.reshape(self.n, 2)[rows.agents])

        broken = lhs(u_rl) < b
        if m == 0 or not broken.any():
            return self._passed(raw, u_rl, h_min, {"rows": float(m), "setup_s": 0.0})
        u_ref = np.clip(u_rl + self.circulation(state, rows, broken, u_rl), self.low, self.high)
        qp, setup_s = self._qp(rows.agents)
        values = lg[qp.e_row, qp.e_slot, qp.e_in] * self.scale[qp.cols]

        def soft() -> Qp:
            return qp.soft()

        return self._solve(
            qp.hard,
            soft,
            values,
            u_rl,
            u_ref,
            b,
            lambda u: bool(np.all(lhs(u) >= b - 1e-3)),
            h_min,
            {"rows": float(m), "setup_s": setup_s},
        )
