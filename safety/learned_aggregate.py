"""Online data aggregation for the learned CBF (the paper's section IV-B): numpy alone.

Between refits the flights' (state, executed action) pairs gather in a :class:`RuntimeWindow`
(X_RL); :func:`select_runtime_pairs` picks from them the pairs of agents that show how to move away
from the unsafe set (P_RL), which the next fit (``safety/learned_fit.py``) adds to P_dem.

Example::

    window = RuntimeWindow(mission.learned_cbf.window)
    window.add(records.state, records.executed)
    p_rl, counts = select_runtime_pairs(
        window.states, window.actions, mission.zone, ckpt.model_numpy(), mission.learned_cbf
    )
"""

from __future__ import annotations

import numpy as np

from flightlab.mission import ZoneSpec
from flightlab.settings.learning import LearnedCbf
from safety.constraints import separations
from safety.learned import NumpyBarrier, PairData, pair_feature_velocity, pair_features
from safety.pairs import pair_indices


def select_runtime_pairs(
    states: np.ndarray,
    actions: np.ndarray,
    zone: ZoneSpec,
    model: NumpyBarrier,
    cfg: LearnedCbf,
) -> tuple[PairData, dict[str, int]]:
    """P_RL from runtime (state, executed action) pairs: the pairs of agents that show how to move
    away from the unsafe set.

    A pair (i, j) at a runtime state is selected when (1) its margin to the nearest collision or
    connectivity boundary lies in ``[eps + 2 lookahead_m, near_m]`` (near the boundary, but far
    enough inside Z that its eps-ball in feature space stays in Z, so D stays inside Z as the
    paper requires), (2) its feature velocity under the executed action points along the inward
    normal (cosine >= ``align_min``; the normal is grad h, or the true constraint's gradient with
    ``align_with: constraint``), and (3) neither agent is within ``boundary_skip_m`` of the
    workspace boundary. Returns the pairs and the counts at each stage.
    """
    states = np.asarray(states, float)
    actions = np.asarray(actions, float)
    if len(states) == 0:
        empty = PairData(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, int))
        return empty, {"runtime_pairs": 0, "near": 0, "aligned": 0, "selected": 0}
    z = pair_features(states, cfg.lookahead_m)  # (T, P, 2)
    zdot = pair_feature_velocity(states, actions, cfg.lookahead_m)
    sep = separations(states)  # (T, P)
    d_min, d_max = zone.min_separation_m, zone.max_separation_m
    margins = []
    if d_min is not None:
        margins.append(sep - d_min)
    if d_max is not None:
        margins.append(d_max - sep)
    if not margins:
        raise ValueError("the mission has no inter-agent constraint to learn")
    stacked = np.stack(margins)
    margin = stacked.min(axis=0)
    near = (margin >= cfg.eps + 2.0 * cfg.lookahead_m) & (margin <= cfg.near_m)
    ws = zone.workspace
    pos = states[..., :2]
    to_wall = np.minimum.reduce(
        [pos[..., 0] - ws.x[0], ws.x[1] - pos[..., 0], pos[..., 1] - ws.y[0], ws.y[1] - pos[..., 1]]
    )  # (T, N)
    i, j = pair_indices(states.shape[1])
    inner = (to_wall[:, i] >= cfg.boundary_skip_m) & (to_wall[:, j] >= cfg.boundary_skip_m)
    if cfg.align_with == "learned":
        _, grad = model(z.reshape(-1, 2))
        grad = grad.reshape(z.shape)
    else:
        # The nearest constraint's inward normal in z: away from the partner for collision,
        # towards it for connectivity (z points from agent i to agent j).
        unit = z / np.maximum(np.linalg.norm(z, axis=-1, keepdims=True), 1e-12)
        kinds = []
        if d_min is not None:
            kinds.append(1.0)
        if d_max is not None:
            kinds.append(-1.0)
        sign = np.array(kinds)[stacked.argmin(axis=0)]
        grad = sign[..., None] * unit
    cos = np.einsum("tpk,tpk->tp", grad, zdot) / np.maximum(
        np.linalg.norm(grad, axis=-1) * np.linalg.norm(zdot, axis=-1), 1e-12
    )
    aligned = near & inner & (cos >= cfg.align_min)
    sel_t, sel_p = np.nonzero(aligned)
    if len(sel_t) > cfg.max_selected:
        keep = np.linspace(0, len(sel_t) - 1, cfg.max_selected).astype(int)
        sel_t, sel_p = sel_t[keep], sel_p[keep]
    counts = {
        "runtime_pairs": int(near.size),
        "near": int(near.sum()),
        "near_inner": int((near & inner).sum()),
        "aligned": int(aligned.sum()),
        "selected": int(len(sel_t)),
    }
    data = PairData(z[sel_t, sel_p], zdot[sel_t, sel_p], sel_t)
    return data, counts


class RuntimeWindow:
    """X_RL: the most recent runtime (state, executed action) pairs, at most ``size`` of them."""

    def __init__(self, size: int) -> None:
        self.size = int(size)
        self.states: np.ndarray | None = None
        self.actions: np.ndarray | None = None

    def add(self, states: np.ndarray, actions: np.ndarray) -> None:
        """Append pairs (rows with non-finite actions, such as terminal rows, are dropped)."""
        ok = np.isfinite(actions).all(axis=(1, 2))
        s, a = np.asarray(states)[ok], np.asarray(actions)[ok]
        if self.states is None:
            self.states, self.actions = s, a
        else:
            self.states = np.concatenate([self.states, s])
            self.actions = np.concatenate([self.actions, a])
        self.states = self.states[-self.size :]
        self.actions = self.actions[-self.size :]

    def __len__(self) -> int:
        return 0 if self.states is None else len(self.states)
