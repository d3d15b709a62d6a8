"""The CBF-QP filter over a batch of environments: one block-structured OSQP problem per tick.

Training steps E environments at once. :class:`BatchCbf` evaluates every environment's barrier
rows together (``barrier.evaluate_batch``: states ``(E, N, 3)`` -> ``h (E, m)``,
``dh (E, m, N, 3)``), passes the environments whose proposals keep every row, and solves the QPs
of the others as one problem: one block of the filter's QP (the barrier's dense row pattern) per
environment that needs a solve, side by side. The problem has room for a power of two of blocks
(set up once per size and updated every tick); spare blocks have their rows switched off
(``l = -inf``). The blocks do not couple, so the problem's solution is each environment's own.
Each environment's last primal and dual iterate warm-starts its block.

The solve stops after ``BLOCK_MAX_ITER`` iterations: a few environments' QPs need thousands where
most need tens, and the iterations run until the slowest block settles. Blocks whose own
residuals meet OSQP's tolerances are kept; an environment whose block has not settled, or breaks
one of its rows, or whose problem fails as a whole, is handed to the layer's single-environment
``filter``, which solves its hard QP and its relaxed one, with their reasons
(``infeasible_relaxed``, ``solver_failed``); so do non-finite inputs. The result per environment
is the single filter's to the solver's tolerance (tested against it).

Why blocks (``docs/safety-chain.md``, "Batches", with the measurements): OSQP's cost per call is
mostly fixed (the update and the Python around it, tens of microseconds), so one call for every
environment that needs a solve costs about what one environment's call costs, where E separate
calls cost E times that. A batched solver of our own would avoid OSQP's iterations but add a
second QP solver to validate against the first; the block problem keeps the one solver and its
settings.

Example::

    batch = BatchCbf(layer)                       # a CbfQpFilter or SparseCbfQpFilter
    out = batch.filter(states, proposals)         # (E, N, 3), (E, N, 2) -> BatchFiltered
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flightlab import dynamics
from safety.layers import BatchFiltered, passed
from safety.qp import OSQP_SETTINGS, Qp

#: A block's solution may break its rows by this much (scaled rate) before the environment is
#: handed to the single filter (the tolerance at which that filter accepts an inaccurate solve).
HOLD_TOL = 1e-3
#: ADMM iterations of one block solve. Most environments' QPs settle in tens of iterations, a few
#: take thousands; the block problem stops here, keeps the blocks that have settled (checked one
#: by one against OSQP's own tolerances) and hands the others to the single filter, whose
#: problem is small enough for its thousands of iterations to be cheap.
BLOCK_MAX_ITER = 200
#: OSQP's absolute and relative tolerance (``OSQP_SETTINGS``), for the per-block check.
EPS = float(OSQP_SETTINGS["eps_abs"])


def _rows_times(lg: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``Lg u`` per environment: ``(E, m, nu)`` times ``(E, nu)`` -> ``(E, m)``."""
    return (lg * u[:, None, :]).sum(axis=-1)


class BatchCbf:
    """The batched form of one CBF-QP layer (see the module docstring).

    ``layer`` is the single-environment filter: its barrier (with ``evaluate_batch``), bounds,
    class-K function, margins, circulation gain and slack weight are used as they are, and its
    ``filter`` takes the environments the block problem cannot settle.
    """

    def __init__(self, layer: Any) -> None:
        self.layer = layer
        b = layer.barrier
        self.m, self.n = b.pattern.shape
        self.nu = 2 * self.n
        rows, cols = [], []
        for j in range(self.m):
            for i in np.flatnonzero(b.pattern[j]):
                rows += [j, j]
                cols += [2 * i, 2 * i + 1]
        self.rows = np.array(rows, dtype=int)
        self.cols = np.array(cols, dtype=int)
        self.coupling = b.pattern.sum(axis=1) >= 2
        self._qps: dict[int, Qp] = {}
        #: Environments solved in the block problem, and those handed to the single filter.
        self.solved = 0
        self.handed_over = 0
        #: ADMM iterations of the block solves, summed.
        self.iterations = 0
        # Each environment's last primal and dual iterate (scaled inputs; row and box duals):
        # the block an environment takes changes from tick to tick, so its warm start is
        # assembled from these before every solve.
        self._wx = self._wy_rows = self._wy_box = np.zeros((0, 0))

    def _qp(self, k: int) -> tuple[Qp, int]:
        """A block problem with room for ``k`` environments (the next power of two, set up on
        first use) and its number of blocks."""
        size = 1 << max(k - 1, 0).bit_length()
        if size not in self._qps:
            lay = self.layer
            e = np.arange(size)[:, None]
            rows = (e * self.m + self.rows).reshape(-1)
            cols = (e * self.nu + self.cols).reshape(-1)
            zl = np.tile(lay.low / lay.scale, size)
            zh = np.tile(lay.high / lay.scale, size)
            self._qps[size] = Qp(
                rows, cols, size * self.m, np.ones(size * self.nu), zl, zh, None, BLOCK_MAX_ITER
            )
        return self._qps[size], size

    def _warm_start(
        self, qp: Qp, size: int, envs: np.ndarray, n_envs: int, z_ref: np.ndarray
    ) -> None:
        """Start the block solve from each environment's last iterate (the reference for an
        environment seen for the first time)."""
        if self._wx.shape[0] != n_envs:
            self._wx = np.full((n_envs, self.nu), np.nan)
            self._wy_rows = np.zeros((n_envs, self.m))
            self._wy_box = np.zeros((n_envs, self.nu))
        k = len(envs)
        x = np.zeros((size, self.nu))
        x[:k] = self._wx[envs]
        fresh = np.isnan(x[:k, 0])
        x[:k][fresh] = z_ref[fresh]
        y_rows = np.zeros((size, self.m))
        y_rows[:k] = self._wy_rows[envs]
        y_box = np.zeros((size, self.nu))
        y_box[:k] = self._wy_box[envs]
        qp.solver.warm_start(x=x.reshape(-1), y=np.concatenate([y_rows.ravel(), y_box.ravel()]))

    def _converged(self, res: Any, k: int, values: np.ndarray, z_ref: np.ndarray) -> np.ndarray:
        """``(k,)``: the blocks whose own dual residual meets OSQP's tolerance (a block problem
        stopped at its iteration cap may have settled most blocks and not the last few)."""
        z = res.x[: k * self.nu].reshape(k, self.nu)
        y_rows = res.y[: k * self.m].reshape(k, self.m)
        size_m = len(res.y) - len(res.x)
        y_box = res.y[size_m : size_m + k * self.nu].reshape(k, self.nu)
        aty = np.zeros((k, self.nu))
        np.add.at(aty, (slice(None), self.cols), values * y_rows[:, self.rows])
        aty += y_box
        r = np.abs(2.0 * z - 2.0 * z_ref + aty).max(axis=1)
        scale = np.maximum.reduce(
            [np.abs(2.0 * z).max(axis=1), np.abs(aty).max(axis=1), np.abs(2.0 * z_ref).max(axis=1)]
        )
        return r <= EPS + EPS * scale

    def _keep_iterate(self, res: Any, k: int, envs: np.ndarray) -> None:
        size_m = len(res.y) - len(res.x)  # the row duals come first, then the box duals
        self._wx[envs] = res.x[: k * self.nu].reshape(k, self.nu)
        self._wy_rows[envs] = res.y[: k * self.m].reshape(k, self.m)
        self._wy_box[envs] = res.y[size_m : size_m + k * self.nu].reshape(k, self.nu)

    def circulation(
        self, states: np.ndarray, dh: np.ndarray, broken: np.ndarray, u: np.ndarray
    ) -> np.ndarray:
        """The circulation term ``(E, 2N)`` of each environment (``CbfQpFilter.circulation``)."""
        lay = self.layer
        rows = broken & self.coupling
        if lay.circulation_gain == 0.0 or not rows.any():
            return np.zeros(u.shape)
        l_m = lay.lookahead_m
        th = states[..., 2]
        head = np.stack([np.cos(th), np.sin(th)], axis=-1)  # (E, N, 2)
        side = np.stack([-np.sin(th), np.cos(th)], axis=-1)
        ua = u.reshape(len(u), self.n, 2)
        pdot = ua[..., :1] * head + l_m * ua[..., 1:] * side
        grad = dh[..., :2] * rows[..., None, None]  # (E, m, N, 2), zero for rows it skips
        norm = np.linalg.norm(grad, axis=-1, keepdims=True)
        unit = np.divide(grad, norm, out=np.zeros_like(grad), where=norm > 1e-12)
        into = np.maximum(-np.einsum("emnk,enk->emn", unit, pdot), 0.0)
        tangent = np.stack([unit[..., 1], -unit[..., 0]], axis=-1)
        bias = lay.circulation_gain * np.einsum("emn,emnk->enk", into, tangent)  # (E, N, 2)
        du = np.stack([np.sum(bias * head, -1), np.sum(bias * side, -1) / l_m], axis=-1)
        return du.reshape(len(u), -1)

    def filter(self, states: np.ndarray, actions: np.ndarray) -> BatchFiltered:
        """Each environment's filtered action ``(E, N, 2)`` and reason ``(E,)``."""
        lay = self.layer
        states = np.asarray(states, float)
        n_envs = len(states)
        raw = np.asarray(actions, float).reshape(n_envs, self.nu)
        out = np.clip(raw, lay.low, lay.high)
        reason = passed(n_envs)
        reason[(out != raw).any(axis=1)] = "clipped"
        single = ~(np.isfinite(raw).all(axis=1) & np.isfinite(states).reshape(n_envs, -1).all(1))
        if self.m == 0:
            return self._finish(states, actions, out, reason, single)
        h, dh = lay.barrier.evaluate_batch(np.where(single[:, None, None], 0.0, states))
        # Lg = dh/dx g(x), Lf = dh/dx f(x), per row: products summed over the state axis
        # (faster than einsum at these sizes).
        lg = (dh[..., None] * dynamics.g(states)[:, None]).sum(axis=-2)
        lg = lg.reshape(n_envs, self.m, self.nu)
        lf = (dh * dynamics.f(states)[:, None]).sum(axis=(-2, -1))
        b = -lay.alpha(h) - lf + lay.margin
        single |= ~(np.isfinite(lg).all(axis=(1, 2)) & np.isfinite(b).all(axis=1))
        broken = _rows_times(lg, out) < b
        need = broken.any(axis=1) & ~single
        envs = np.flatnonzero(need)
        if len(envs):
            k = len(envs)
            u_ref = np.clip(
                out[envs] + self.circulation(states[envs], dh[envs], broken[envs], out[envs]),
                lay.low,
                lay.high,
            )
            qp, size = self._qp(k)
            values = np.zeros((size, len(self.rows)))
            values[:k] = lg[envs[:, None], self.rows, self.cols] * lay.scale[self.cols]
            z_ref = np.zeros((size, self.nu))
            z_ref[:k] = u_ref / lay.scale
            b_all = np.full((size, self.m), -np.inf)
            b_all[:k] = b[envs]
            self._warm_start(qp, size, envs, n_envs, z_ref[:k])
            res = qp.solve(values.reshape(-1), (-2.0 * z_ref).reshape(-1), b_all.reshape(-1))
            lay.solves += k
            self.iterations += res.info.iter
            if res.info.status_val in (1, 2, -2):  # solved, inaccurate, or out of iterations
                self._keep_iterate(res, k, envs)
                u = res.x[: k * self.nu].reshape(k, self.nu) * lay.scale
                u = np.clip(u, lay.low, lay.high)
                holds = (_rows_times(lg[envs], u) >= b[envs] - HOLD_TOL).all(axis=1)
                if res.info.status_val != 1:
                    holds &= self._converged(res, k, values[:k], z_ref[:k])
                out[envs[holds]] = u[holds]
                reason[envs[holds]] = "filtered"
                single[envs[~holds]] = True
                self.solved += int(holds.sum())
            else:
                qp.reset_warm_start()
                single[envs] = True
        return self._finish(states, actions, out, reason, single)

    def _finish(
        self,
        states: np.ndarray,
        actions: np.ndarray,
        out: np.ndarray,
        reason: np.ndarray,
        single: np.ndarray,
    ) -> BatchFiltered:
        """Hand the environments marked ``single`` to the layer's own filter."""
        lay = self.layer
        for e in np.flatnonzero(single):
            res = lay.filter(states[e], actions[e])
            out[e] = np.asarray(res.action).reshape(-1)
            reason[e] = res.reason
            self.handed_over += 1
        return BatchFiltered(out.reshape(np.shape(actions)), reason)
