"""The learned control barrier function at runtime (the paper's section III): numpy alone.

**Feature map.** The inter-agent constraints (collision, connectivity) are learned as one
function ``h(z)`` of a pair of agents, shared by every pair: ``z = p~_j - p~_i`` is the relative
position of their look-ahead points (``p~ = p + l [cos th, sin th]``, as in
``safety/barriers.py``), so ``h`` has relative degree 1 in both inputs and every pair gives one row
of the CBF-QP. The network is symmetrised, ``h(z) = (net(z) + net(-z)) / 2``, so the order of
the pair does not matter. Obstacles and the workspace boundary stay analytic rows. This is the
space the paper plots h in (its Fig. 3b and 4a: h over the relative position of two agents).

A flight with a learned CBF needs this module and ``safety/learned_checkpoint.py`` (both on
numpy only, tested). Learning h needs torch and scipy, in their own modules:
``safety/learned_fit.py`` (the sets, the loss, the fit), ``safety/learned_report.py`` (the
Lipschitz bounds and the validity report) and ``safety/learned_aggregate.py`` (runtime data
aggregation, numpy).

Example::

    ckpt = load_checkpoint("runs/cbf/cbf.pt")                   # safety.learned_checkpoint
    barrier = LearnedBarriers(mission.zone, ckpt.model_numpy(), ckpt.lookahead_m)
    h, dh = barrier.evaluate(state)                             # (m,), (m, N, 3)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flightlab import dynamics
from flightlab.mission import ZoneSpec
from safety.barriers import LookaheadBarriers
from safety.pairs import pair_indices

# -- features ------------------------------------------------------------------------------------


def pair_features(state: np.ndarray, l_m: float) -> np.ndarray:
    """``z = p~_j - p~_i`` for every pair ``i < j``: ``(..., P, 2)``, m."""
    state = np.asarray(state, float)
    th = state[..., 2]
    q = state[..., :2] + l_m * np.stack([np.cos(th), np.sin(th)], axis=-1)
    i, j = pair_indices(state.shape[-2])
    return q[..., j, :] - q[..., i, :]


def pair_jacobian(state: np.ndarray, l_m: float) -> np.ndarray:
    """``dz/dx`` for every pair: ``(P, 2, N, 3)`` at one joint state ``(N, 3)``."""
    n = state.shape[0]
    i, j = pair_indices(n)
    th = state[:, 2]
    dq = np.zeros((n, 2, 3))  # dq_a / dx_a
    dq[:, 0, 0] = 1.0
    dq[:, 1, 1] = 1.0
    dq[:, 0, 2] = -l_m * np.sin(th)
    dq[:, 1, 2] = l_m * np.cos(th)
    out = np.zeros((len(i), 2, n, 3))
    r = np.arange(len(i))
    out[r, :, j, :] = dq[j]
    out[r, :, i, :] = -dq[i]
    return out


def pair_feature_velocity(state: np.ndarray, action: np.ndarray, l_m: float) -> np.ndarray:
    """``zdot = dz/dx (f + g u)`` for every pair, ``(..., P, 2)``, from the shared dynamics."""
    state = np.asarray(state, float)
    xdot = dynamics.xdot(state, np.asarray(action, float))
    th = state[..., 2]
    qdot = xdot[..., :2] + l_m * np.stack([-np.sin(th), np.cos(th)], axis=-1) * xdot[..., 2:3]
    i, j = pair_indices(state.shape[-2])
    return qdot[..., j, :] - qdot[..., i, :]


@dataclass(frozen=True)
class PairData:
    """Expert (or runtime) pairs in feature space: ``z``, ``zdot`` ``(M, 2)`` and the episode."""

    z: np.ndarray
    zdot: np.ndarray
    group: np.ndarray


def expert_pairs(
    states: np.ndarray, actions: np.ndarray, l_m: float, groups: np.ndarray | None = None
) -> PairData:
    """Every pair of every (state, action) as feature-space data (``groups``: one per state)."""
    z = pair_features(states, l_m)
    zdot = pair_feature_velocity(states, actions, l_m)
    p = z.shape[1]
    g = np.zeros(len(states), int) if groups is None else np.asarray(groups)
    return PairData(z.reshape(-1, 2), zdot.reshape(-1, 2), np.repeat(g, p))


# -- the model -----------------------------------------------------------------------------------


#: Rows of one pass through :class:`NumpyBarrier` (larger inputs go in chunks of this many).
CHUNK_ROWS = 1024


def _tanh(x: np.ndarray) -> np.ndarray:
    """``tanh`` through ``exp`` (numpy's ``exp`` is vectorised, its ``tanh`` is not: 1.5x faster
    here), to within 3e-16 of ``np.tanh`` (tested)."""
    e = np.exp(-2.0 * np.abs(x))
    return np.copysign((1.0 - e) / (1.0 + e), x)


class NumpyBarrier:
    """The inference-only barrier network: ``h`` and ``dh/dz`` in numpy (no autograd).

    ``h(z) = (mlp(s z) + mlp(-s z)) / 2``, a tanh MLP of the ``weights`` ``(out, in)`` and
    ``biases`` of its layers with input scale ``s``; the gradient is the network's own backward
    pass written out (tested against torch's autograd and finite differences); it is what the
    filter calls every tick. ``safety.learned_fit.BarrierNet.to_numpy`` makes one of a trained
    network; a checkpoint holds one (``safety.learned_checkpoint``).
    """

    def __init__(
        self,
        weights: list[np.ndarray],
        biases: list[np.ndarray],
        scale: float,
        symmetric: bool = True,
    ) -> None:
        self.weights = [np.asarray(w, dtype=float) for w in weights]
        self.biases = [np.asarray(b, dtype=float) for b in biases]
        shapes = [w.shape for w in self.weights]
        chained = (
            len(shapes) == len(self.biases) >= 1
            and all(len(s) == 2 for s in shapes)
            and shapes[-1][0] == 1
            and all(a[0] == b[1] for a, b in zip(shapes, shapes[1:]))
            and all(b.shape == (s[0],) for b, s in zip(self.biases, shapes))
        )
        if not chained:
            raise ValueError(
                f"layers of weights {shapes} and biases {[b.shape for b in self.biases]} do not "
                "make a network of one output"
            )
        self.scale = float(scale)
        self.symmetric = bool(symmetric)

    @property
    def hidden(self) -> tuple[int, ...]:
        """Hidden layer widths."""
        return tuple(len(b) for b in self.biases[:-1])

    def _one(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        acts = []
        a = s
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            a = _tanh(a @ w.T + b)
            acts.append(a)
        h = (a @ self.weights[-1].T + self.biases[-1])[..., 0]
        g = np.broadcast_to(self.weights[-1][0], a.shape)
        for w, act in zip(reversed(self.weights[:-1]), reversed(acts)):
            g = (g * (1.0 - act**2)) @ w
        return h, g

    def __call__(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``h`` ``(...,)`` and ``dh/dz`` ``(..., d)`` at ``z`` ``(..., d)``."""
        z = np.asarray(z, float)
        lead, d = z.shape[:-1], z.shape[-1]
        # One 2-D matrix through the layers: a stack of tiny matrices would be multiplied one
        # by one (numpy's batched matmul), 10x slower at a batch of 64 environments.
        s = z.reshape(-1, d) * self.scale
        if len(s) <= CHUNK_ROWS:
            h, g = self._rows(s)
        else:
            # Rows are independent: in chunks whose layers stay in the core's cache (the
            # validity report's 10^5 points: half the time of one pass, the same values).
            h, g = np.empty(len(s)), np.empty_like(s)
            for i in range(0, len(s), CHUNK_ROWS):
                h[i : i + CHUNK_ROWS], g[i : i + CHUNK_ROWS] = self._rows(s[i : i + CHUNK_ROWS])
        return h.reshape(lead), (g * self.scale).reshape(lead + (d,))

    def _rows(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``h`` and ``dh/ds`` of the scaled rows ``s`` ``(M, d)``."""
        if self.symmetric:
            # Both halves in one pass (twice the rows, half the calls).
            h2, g2 = self._one(np.concatenate([s, -s]))
            n = len(s)
            return 0.5 * (h2[:n] + h2[n:]), 0.5 * (g2[:n] - g2[n:])
        return self._one(s)


class LearnedBarriers:
    """Rows for the CBF-QP: the learned h for every pair, then analytic obstacle/boundary rows.

    Implements :class:`safety.barriers.Barrier`; ``dh/dx = dh/dz dz/dx`` (network gradient times
    the feature map's Jacobian).
    """

    def __init__(self, zone: ZoneSpec, model: NumpyBarrier, lookahead_m: float) -> None:
        self.model = model
        self.l = float(lookahead_m)
        n = zone.n_agents
        self.n_agents = n
        self._pi, self._pj = pair_indices(n)
        self.analytic = LookaheadBarriers(zone.without_pairs(), max(lookahead_m, 0.0))
        n_pairs = len(self._pi)
        pattern = np.zeros((n_pairs, n), bool)
        pattern[np.arange(n_pairs), self._pi] = True
        pattern[np.arange(n_pairs), self._pj] = True
        self.pattern = np.concatenate([pattern, self.analytic.pattern])
        self.labels = (
            tuple(f"learned:{i}-{j}" for i, j in zip(self._pi, self._pj)) + self.analytic.labels
        )
        self.n_rows = len(self.labels)

    def pair_values(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Learned ``h`` ``(P,)`` and ``dh/dx`` ``(P, N, 3)`` of every pair."""
        z = pair_features(state, self.l)
        h, g = self.model(z)
        jac = pair_jacobian(state, self.l)
        return h, np.einsum("pk,pkna->pna", g, jac)

    def evaluate(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values ``(m,)`` and Jacobians ``(m, N, 3)``: learned pair rows, then analytic rows."""
        state = np.asarray(state, float)
        h, dh = self.pair_values(state)
        ha, dha = self.analytic.evaluate(state)
        return np.concatenate([h, ha]), np.concatenate([dh, dha])

    def evaluate_batch(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`evaluate` of E joint states ``(E, N, 3)``: ``(E, m)`` and ``(E, m, N, 3)``."""
        states = np.asarray(states, float)
        h, dh = self.pair_values_batch(states)
        ha, dha = self.analytic.evaluate_batch(states)
        return np.concatenate([h, ha], axis=1), np.concatenate([dh, dha], axis=1)

    def pair_values_batch(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`pair_values` of E joint states ``(E, N, 3)``: ``(E, P)`` and
        ``(E, P, N, 3)``."""
        states = np.asarray(states, float)
        h, g = self.model(pair_features(states, self.l))  # (E, P), (E, P, 2)
        # dz/dx of pair (i, j): +dq_j/dx_j on agent j, -dq_i/dx_i on agent i (pair_jacobian).
        th = states[..., 2]
        dq = np.zeros(states.shape[:2] + (2, 3))  # (E, N, 2, 3): dq_a / dx_a
        dq[..., 0, 0] = 1.0
        dq[..., 1, 1] = 1.0
        dq[..., 0, 2] = -self.l * np.sin(th)
        dq[..., 1, 2] = self.l * np.cos(th)
        n_envs, n = states.shape[:2]
        dh = np.zeros((n_envs, len(self._pi), n, 3))
        r = np.arange(len(self._pi))
        dh[:, r, self._pj] = np.einsum("epk,epka->epa", g, dq[:, self._pj])
        dh[:, r, self._pi] = -np.einsum("epk,epka->epa", g, dq[:, self._pi])
        return h, dh
