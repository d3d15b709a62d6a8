"""One OSQP problem of the CBF-QP's shape, set up once and updated every tick.

Over scaled inputs ``z`` (and, if relaxed, one slack per row) it solves

    min  |z - z_ref|^2 + |s|^2      s.t.  Lg z + s / sqrt(rho) >= b,  z_low <= z <= z_high,  s >= 0

with the structural entries of ``Lg`` given once (explicit entries: a zero keeps its slot, so
OSQP's ``Ax`` update keeps its order). The single-environment filters of ``safety/cbf.py`` hold
one per row set; the batched filter (``safety/cbf_batch.py``) one over E environments' blocks.

Example::

    qp = Qp(rows, cols, m, np.ones(nu), z_low, z_high, slack_weight=None)
    res = qp.solve(lg_values, -2.0 * z_ref, b)
"""

from __future__ import annotations

import numpy as np
import osqp
import scipy.sparse as sp

#: OSQP settings of both problems (see docs/benchmarks.md for what they cost).
OSQP_SETTINGS: dict[str, object] = {
    "verbose": False,
    "polishing": False,
    "warm_starting": True,
    # 1e-4 leaves row residuals of ~1e-4 m/s (5e-6 m per 50 ms step), far inside the look-ahead
    # margin, and cuts the tail of ADMM iterations by half against 1e-6 (measured on swap4).
    "eps_abs": 1e-4,
    "eps_rel": 1e-4,
    "max_iter": 4000,
    "check_termination": 5,
    # rho is adapted when the residuals' ratio calls for a change of 2x (OSQP's default: 5x).
    # In the jams of 16 agents at a ring's centre the QPs needed 1000-4000 ADMM iterations;
    # this halved the median on those QPs (captured from flights) and took the tick's p99 from
    # 5.4 to 3.8 ms (sparse) and 16.6 to 10.1 ms (dense) on bench/bench_scaling.py's 16-agent
    # ring; 2 and 8 agents unchanged (0.8 and 1.6-1.8 ms).
    "adaptive_rho_tolerance": 2.0,
}


class Qp:
    """One OSQP problem over ``u`` (and, if ``slack``, one slack per barrier row), set up once."""

    def __init__(
        self,
        rows: np.ndarray,
        cols: np.ndarray,
        m: int,
        w: np.ndarray,
        low: np.ndarray,
        high: np.ndarray,
        slack_weight: float | None,
        max_iter: int | None = None,
    ) -> None:
        """``max_iter``: ADMM iterations before OSQP gives up (default: ``OSQP_SETTINGS``)."""
        nu = len(w)
        ns = m if slack_weight is not None else 0
        self.nu, self.m = nu, m
        # A = [[Lg, I_s], [I_nu, 0], [0, I_s]] with explicit entries: a zero value keeps its
        # slot, so an ``Ax`` update keeps its order.
        a_rows = [rows, m + np.arange(nu)]
        a_cols = [cols, np.arange(nu)]
        if ns:
            a_rows += [np.arange(m), m + nu + np.arange(m)]
            a_cols += [nu + np.arange(m), nu + np.arange(m)]
        # The slack runs scaled, s = s' / sqrt(rho), so the Hessian is 2 I throughout.
        self.slack_scale = 1.0 / np.sqrt(slack_weight) if ns else 1.0
        a_rows_all = np.concatenate(a_rows)
        a_cols_all = np.concatenate(a_cols)
        shape = (m + nu + ns, nu + ns)
        # The CSC order of every structural entry, built here (not by scipy, which would drop
        # an explicit zero): by column, then by row. ``slot[e]`` is entry e's place in ``Ax``.
        order = np.lexsort((a_rows_all, a_cols_all))
        slot = np.empty(len(order), dtype=int)
        slot[order] = np.arange(len(order))
        indices = a_rows_all[order]
        indptr = np.concatenate([[0], np.cumsum(np.bincount(a_cols_all, minlength=shape[1]))])
        self._lg_slots = slot[: len(rows)]
        self.ax = np.ones(len(order))
        if ns:
            self.ax[slot[len(rows) + nu : len(rows) + nu + m]] = self.slack_scale
        diag = np.concatenate([2.0 * w, np.full(ns, 2.0)])
        self.q = np.zeros(nu + ns)
        self.l = np.concatenate([np.zeros(m), low, np.zeros(ns)])
        self.u = np.concatenate([np.full(m, np.inf), high, np.full(ns, np.inf)])
        # The builtin algebra by name: OSQP's default probes for the CUDA and MKL ones first,
        # 0.2 ms per set-up, which the sparse filter pays whenever its rows change.
        self.solver = osqp.OSQP(algebra="builtin")
        self.solver.setup(
            P=sp.csc_matrix(
                (diag, np.arange(nu + ns), np.arange(nu + ns + 1)), shape=(nu + ns,) * 2
            ),
            q=self.q,
            A=sp.csc_matrix((self.ax.copy(), indices, indptr), shape=shape),
            l=self.l,
            u=self.u,
            **{**OSQP_SETTINGS, **({} if max_iter is None else {"max_iter": max_iter})},
        )

    def reset_warm_start(self) -> None:
        """Forget the last iterate (after a failed solve it may be garbage)."""
        self.solver.warm_start(x=np.zeros(len(self.q)), y=np.zeros(len(self.l)))

    def solve(self, lg_values: np.ndarray, q_u: np.ndarray, b: np.ndarray):  # noqa: ANN201
        """Update the changing data and solve; returns OSQP's result."""
        self.ax[self._lg_slots] = lg_values
        self.q[: self.nu] = q_u
        self.l[: self.m] = b
        self.solver.update(q=self.q, l=self.l, Ax=self.ax)
        return self.solver.solve(raise_error=False)
