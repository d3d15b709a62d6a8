"""The predictive shield (the paper's section IV-D): look H steps ahead before letting an action go.

From the current joint state, the shield predicts H steps with the known dynamics
(:func:`flightlab.dynamics.step`, the model the simulator integrates) holding the proposed
(CBF-filtered) action. If no constraint of the safe zone Z would be violated, the action passes.
Otherwise it adds Gaussian noise to the action and tries again, up to ``max_tries`` candidates
(drawn and rolled out together, vectorised; the first safe one in drawing order is taken, so
``tries`` counts as in the paper's sequential resampling). If none is safe, every agent stops:
with the unicycle model a stopped agent stays where it is, so stopping keeps a safe state safe.

A state that already violates a constraint (measurement noise, a mission started outside Z) does
not make every candidate fail: a candidate is accepted if no margin gets worse than
``min(0, current margin)`` over the horizon.

**Sparse pairs** (``sparse=True``). An agent's centre moves at most ``v_max dt`` per step
whatever the candidate (they are clipped to the bounds), so over the horizon a pair's distance
changes by at most ``reach = 2 v_max H dt``. A pair farther apart than ``d_min + reach`` keeps a
positive collision margin, and one closer than ``d_max - reach`` a positive connectivity margin,
for every candidate: neither can fail the check, and the shield leaves them out (found with a
k-d tree, ``safety/neighbours.py``). It accepts exactly the candidates the dense check accepts
(tested).

**Batches** (:meth:`PredictiveShield.filter_batch`): the proposals of E environments are rolled
out together, then the candidates of every environment that needs them, ``(H, E', K, N, 3)`` in
one evaluation. Environment ``e`` draws its candidates from its own stream, seeded
``[seed, e]``, so each environment resamples as a shield of that seed would alone (tested).

Example::

    shield = PredictiveShield(SafeZone(mission.zone), low, high, mission.dt_s, horizon=10)
    out = shield.filter(state, cbf_action)
    out.reason, out.details["tries"]      # "pass" | "resampled" | "fallback_stop"
"""

from __future__ import annotations

import numpy as np

from flightlab import dynamics
from safety.constraints import PairSubset, SafeZone
from safety.layers import PASS, BatchFiltered, Filtered, passed
from safety.neighbours import pairs_beyond, pairs_within

#: Margins may get worse by this much (m) before a candidate counts as unsafe (rounding).
MARGIN_TOL = 1e-9


class PredictiveShield:
    """H-step look-ahead with Gaussian resampling and a stop fallback."""

    name = "shield"

    def __init__(
        self,
        zone: SafeZone,
        low: np.ndarray,
        high: np.ndarray,
        dt_s: float,
        horizon: int = 10,
        noise_std: float = 0.3,
        max_tries: int = 64,
        seed: int | list[int] = 0,
        sparse: bool = True,
    ) -> None:
        if horizon < 1 or max_tries < 1:
            raise ValueError("horizon and max_tries must be at least 1")
        self.zone = zone
        self.low = np.asarray(low, float)
        self.high = np.asarray(high, float)
        self.dt_s = float(dt_s)
        self.horizon = int(horizon)
        self.max_tries = int(max_tries)
        #: Noise standard deviation per input, as a fraction of each input's range.
        self.sigma = float(noise_std) * (self.high - self.low)
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        #: One random stream per environment of :meth:`filter_batch` (seeded ``[seed, e]``).
        self._batch_rngs: list[np.random.Generator] = []
        self.sparse = bool(sparse)
        v_max = max(abs(self.low[0]), abs(self.high[0]))
        #: How far a pair's distance can change over the horizon, m (``2 v_max H dt``).
        self.reach_m = 2.0 * float(v_max) * self.horizon * self.dt_s

    def reset(self) -> None:
        """Keep the random stream running: a flight is reproducible from its seed."""

    def pairs(self, state: np.ndarray) -> PairSubset | None:
        """The pairs that can reach a bound within the horizon from ``state`` (None: every
        pair; also for a state that is not finite, whose margins then fail as they would)."""
        if not self.sparse or state.shape[0] < 2 or not np.all(np.isfinite(state[:, :2])):
            return None
        z = self.zone
        none = (np.zeros(0, np.intp), np.zeros(0, np.intp))
        p = np.asarray(state, float)[:, :2]
        coll = pairs_within(p, z.d_min + self.reach_m) if z.d_min is not None else none
        conn = pairs_beyond(p, z.d_max - self.reach_m) if z.d_max is not None else none
        return PairSubset(coll, conn)

    def safe_for_horizon(
        self, state: np.ndarray, candidates: np.ndarray, pairs: PairSubset | None = None
    ) -> np.ndarray:
        """``(K,)`` bool: candidate actions ``(K, N, 2)`` held for H steps keep Z (or don't worsen).

        ``pairs``: the pairs to check (default: :meth:`pairs` of ``state``).
        """
        if pairs is None:
            pairs = self.pairs(state)
        floor = np.minimum(self.zone.flat_margins(state, pairs), 0.0) - MARGIN_TOL
        states = dynamics.rollout(state, candidates, self.dt_s, self.horizon)  # (H, K, N, 3)
        return np.all(self.zone.flat_margins(states, pairs) >= floor, axis=(0, 2))

    def filter(self, state: np.ndarray, action: np.ndarray) -> Filtered:
        """Pass, resample or stop; details hold the number of tries."""
        action = np.clip(np.asarray(action, float), self.low, self.high)
        pairs = self.pairs(state)
        if self.safe_for_horizon(state, action[None], pairs)[0]:
            return Filtered(action, PASS, {"tries": 0.0, "moved": 0.0})
        noise = self._rng.normal(0.0, 1.0, (self.max_tries,) + action.shape) * self.sigma
        candidates = np.clip(action + noise, self.low, self.high)
        ok = self.safe_for_horizon(state, candidates, pairs)
        if ok.any():
            k = int(np.argmax(ok))
            moved = float(np.linalg.norm(candidates[k] - action))
            return Filtered(candidates[k], "resampled", {"tries": float(k + 1), "moved": moved})
        stop = np.zeros_like(action)
        moved = float(np.linalg.norm(action))
        return Filtered(stop, "fallback_stop", {"tries": float(self.max_tries), "moved": moved})

    def filter_batch(self, states: np.ndarray, actions: np.ndarray) -> BatchFiltered:
        """:meth:`filter` for each of E environments, states ``(E, N, 3)`` and proposals
        ``(E, N, 2)``; environment ``e`` resamples from its own stream (seeded ``[seed, e]``).

        Every pair is checked (the sparse subset accepts the same candidates)."""
        states = np.asarray(states, float)
        actions = np.clip(np.asarray(actions, float), self.low, self.high)
        n_envs = len(states)
        while len(self._batch_rngs) < n_envs:
            self._batch_rngs.append(
                np.random.default_rng([*np.atleast_1d(self.seed), len(self._batch_rngs)])
            )
        reason = passed(n_envs)
        floor = np.minimum(self.zone.flat_margins(states), 0.0) - MARGIN_TOL  # (E, M)
        rolled = dynamics.rollout(states, actions, self.dt_s, self.horizon)  # (H, E, N, 3)
        ok = np.all(self.zone.flat_margins(rolled) >= floor, axis=(0, 2))
        bad = np.flatnonzero(~ok)
        if not len(bad):
            return BatchFiltered(actions, reason)
        shape = (self.max_tries,) + actions.shape[1:]
        noise = np.stack([self._batch_rngs[e].normal(0.0, 1.0, shape) for e in bad]) * self.sigma
        candidates = np.clip(actions[bad, None] + noise, self.low, self.high)  # (F, K, N, 2)
        rolled = dynamics.rollout(states[bad, None], candidates, self.dt_s, self.horizon)
        safe = np.all(self.zone.flat_margins(rolled) >= floor[bad, None], axis=(0, 3))  # (F, K)
        out = actions.copy()
        found = safe.any(axis=1)
        first = np.argmax(safe, axis=1)
        out[bad[found]] = candidates[np.flatnonzero(found), first[found]]
        out[bad[~found]] = 0.0
        reason[bad[found]] = "resampled"
        reason[bad[~found]] = "fallback_stop"
        return BatchFiltered(out, reason)
