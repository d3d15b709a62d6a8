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
#: Environments per block problem.
BLOCK_ENVS = 16
#: OSQP's absolute and relative tolerance (``OSQP_SETTINGS``), for the per-block check.
EPS = float(OSQP_SETTINGS["eps_abs"])


#: Active-set iterations of :func:`project` before an environment is left to OSQP.
PROJECTION_ITERS = 6


def project(
    g: np.ndarray, b: np.ndarray, z_ref: np.ndarray, iters: int = PROJECTION_ITERS
) -> tuple[np.ndarray, np.ndarray]:
    """The point of ``{z : g z >= b}`` nearest ``z_ref``, for k problems at once, by active sets.

    ``g`` ``(k, c, n)``, ``b`` ``(k, c)``, ``z_ref`` ``(k, n)``. Starting from the rows
    ``z_ref`` breaks, each iteration solves the projection onto the active rows as equalities
    (``z = z_ref + g_A^T lam``, ``g_A g_A^T lam = b_A - g_A z_ref``), drops rows with
    ``lam < 0`` and adds rows the new ``z`` breaks. Returns ``z`` ``(k, n)`` and ``ok`` ``(k,)``:
    where ``ok``, ``z`` meets the KKT conditions of the QP (every row holds to 1e-9, every
    multiplier is non-negative; stationarity and complementarity hold by construction), so it is
    the QP's exact solution; elsewhere it is not to be used.
    """
    k, c, _ = g.shape
    q = g @ g.transpose(0, 2, 1)  # (k, c, c)
    rhs = b - (g @ z_ref[..., None])[..., 0]
    active = rhs > 0.0
    eye = np.eye(c)
    z = z_ref.copy()
    ok = np.zeros(k, bool)
    lam = np.zeros((k, c))
    for _ in range(iters):
        both = active[:, :, None] & active[:, None, :]
        m = np.where(both, q, eye) + 1e-12 * eye
        try:
            lam = np.linalg.solve(m, np.where(active, rhs, 0.0)[..., None])[..., 0]
        except np.linalg.LinAlgError:  # dependent active rows in some problem: OSQP's turn
            return z, np.zeros(k, bool)
        lam = np.where(active, lam, 0.0)
        z = z_ref + (lam[:, None, :] @ g)[:, 0]
        slack = (g @ z[..., None])[..., 0] - b
        broken = slack < -1e-9
        negative = lam < -1e-12
        ok = ~(broken.any(axis=1) | negative.any(axis=1)) & np.isfinite(z).all(axis=1)
        if ok.all():
            break
        # Drop the rows that pull the wrong way, add the rows still broken.
        active = (active & ~negative) | broken
    return z, ok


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
        self._qps: dict[tuple[int, int | None], Qp] = {}
        #: Environments solved in the block problem, and those handed to the single filter.
        self.solved = 0
        self.handed_over = 0
        #: Environments solved exactly by the active-set projection.
        self.projected = 0
        #: Block problems solved, and their ADMM iterations, summed.
        self.block_solves = 0
        self.iterations = 0
        # Each environment's last primal and dual iterate (scaled inputs; row and box duals):
        # the block an environment takes changes from tick to tick, so its warm start is
        # assembled from these before every solve.
        self._wx = self._wy_rows = self._wy_box = np.zeros((0, 0))

    def _solve_blocks(
        self,
        envs: np.ndarray,
        n_envs: int,
        values: np.ndarray,
        z_ref: np.ndarray,
        b: np.ndarray,
        max_iter: int | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Solve the QPs of ``envs`` as blocks of one problem: their actions ``(k, 2N)`` and
        which blocks settled (``max_iter`` None: OSQP's cap)."""
        lay = self.layer
        k = len(envs)
        qp, size = self._qp(k, max_iter)
        vals = np.zeros((size, len(self.rows)))
        vals[:k] = values
        z_all = np.zeros((size, self.nu))
        z_all[:k] = z_ref
        b_all = np.full((size, self.m), -np.inf)
        b_all[:k] = b
        self._warm_start(qp, size, envs, n_envs, z_ref)
        res = qp.solve(vals.reshape(-1), (-2.0 * z_all).reshape(-1), b_all.reshape(-1))
        self.iterations += res.info.iter
        self.block_solves += 1
        status = res.info.status_val
        if status not in (1, 2, -2):  # not solved, inaccurate or out of iterations: none kept
            qp.reset_warm_start()
            return np.zeros((k, self.nu)), np.zeros(k, bool)
        self._keep_iterate(res, k, envs)
        u = np.clip(res.x[: k * self.nu].reshape(k, self.nu) * lay.scale, lay.low, lay.high)
        if status == 1:
            return u, np.ones(k, bool)
        return u, self._converged(res, k, values, z_ref)

    def _qp(self, k: int, max_iter: int | None) -> tuple[Qp, int]:
        """A block problem with room for ``k`` environments (the next power of two, set up on
        first use; ``max_iter`` None: OSQP's cap) and its number of blocks."""
        size = 1 << max(k - 1, 0).bit_length()
        if (size, max_iter) not in self._qps:
            lay = self.layer
            e = np.arange(size)[:, None]
            rows = (e * self.m + self.rows).reshape(-1)
            cols = (e * self.nu + self.cols).reshape(-1)
            zl = np.tile(lay.low / lay.scale, size)
            zh = np.tile(lay.high / lay.scale, size)
            self._qps[size, max_iter] = Qp(
                rows, cols, size * self.m, np.ones(size * self.nu), zl, zh, None, max_iter
            )
        return self._qps[size, max_iter], size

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
        into = np.maximum(-(unit * pdot[:, None]).sum(axis=-1), 0.0)  # (E, m, N)
        tangent = np.stack([unit[..., 1], -unit[..., 0]], axis=-1)
        bias = lay.circulation_gain * (into[..., None] * tangent).sum(axis=1)  # (E, N, 2)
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
        h, dh = lay.barrier.evaluate_batch(
            np.where(single[:, None, None], 0.0, states) if single.any() else states
        )
        lf, lg = dynamics.lie_derivatives(dh, states)
        lg = lg.reshape(n_envs, self.m, self.nu)
        b = -lay.alpha(h) - lf + lay.margin
        single |= ~(np.isfinite(lg).all(axis=(1, 2)) & np.isfinite(b).all(axis=1))
        broken = _rows_times(lg, out) < b
        need = broken.any(axis=1) & ~single
        envs = np.flatnonzero(need)
        if len(envs):
            u_ref = np.clip(
                out[envs] + self.circulation(states[envs], dh[envs], broken[envs], out[envs]),
                lay.low,
                lay.high,
            )
            z_ref = u_ref / lay.scale
            lay.solves += len(envs)
            # Most QPs are settled exactly by a few active-set steps (checked against the KKT
            # conditions); OSQP's blocks take the rest.
            g_rows = lg[envs] * lay.scale  # scaled inputs
            eye = np.eye(self.nu)
            g_all = np.concatenate(
                [
                    g_rows,
                    np.broadcast_to(eye, (len(envs),) + eye.shape),
                    np.broadcast_to(-eye, (len(envs),) + eye.shape),
                ],
                axis=1,
            )
            b_all = np.concatenate(
                [
                    b[envs],
                    np.broadcast_to(lay.low / lay.scale, (len(envs), self.nu)),
                    np.broadcast_to(-lay.high / lay.scale, (len(envs), self.nu)),
                ],
                axis=1,
            )
            z, exact = project(g_all, b_all, z_ref, PROJECTION_ITERS)
            done = envs[exact]
            out[done] = np.clip(z[exact] * lay.scale, lay.low, lay.high)
            reason[done] = "filtered"
            self.projected += len(done)
            envs, z_ref = envs[~exact], z_ref[~exact]
            values = lg[envs[:, None], self.rows, self.cols] * lay.scale[self.cols]
            # Round 1 with the iteration cap, round 2 (OSQP's own cap) for the blocks that had
            # not settled; what still has not goes to the single filter.
            for rounds_max_iter in (BLOCK_MAX_ITER, None):
                if not len(envs):
                    break
                u = np.zeros((len(envs), self.nu))
                settled = np.zeros(len(envs), bool)
                for c in range(0, len(envs), BLOCK_ENVS):
                    part = slice(c, c + BLOCK_ENVS)
                    u[part], settled[part] = self._solve_blocks(
                        envs[part],
                        n_envs,
                        values[part],
                        z_ref[part],
                        b[envs[part]],
                        rounds_max_iter,
                    )
                ok = settled & (_rows_times(lg[envs], u) >= b[envs] - HOLD_TOL).all(axis=1)
                out[envs[ok]] = u[ok]
                reason[envs[ok]] = "filtered"
                self.solved += int(ok.sum())
                envs, values, z_ref = envs[~ok], values[~ok], z_ref[~ok]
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
