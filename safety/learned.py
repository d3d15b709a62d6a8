"""The learned control barrier function (the paper's sections III, IV-B and IV-C).

**Feature map.** The inter-agent constraints (collision, connectivity) are learned as one
function ``h(z)`` of a pair of agents, shared by every pair: ``z = p~_j - p~_i`` is the relative
position of their look-ahead points (``p~ = p + l [cos th, sin th]``, as in
``safety/barriers.py``), so ``h`` has relative degree 1 in both inputs and every pair gives one row
of the CBF-QP. The network is symmetrised, ``h(z) = (net(z) + net(-z)) / 2``, so the order of
the pair does not matter. Obstacles and the workspace boundary stay analytic rows. This is the
space the paper plots h in (its Fig. 3b and 4a: h over the relative position of two agents).

**Sets** (in z, with p-norm balls): D is the union of the eps-balls around the expert features;
L = {z : 0 < dist(z, D) <= sigma} is the layer of width sigma outside D; X_L is an eps_bar-net
of L, sampled around the expert features, rejecting candidates within eps of any expert feature
(k-d tree) and thinned on a grid; X_bar_safe keeps the expert features at least
(gamma_safe + gamma_unsafe) / L_h from X_L.

**Loss** (the unconstrained relaxation of the paper's problem (7))::

    lambda_theta |theta|^2 + lambda_s T_s + lambda_u T_u + lambda_e T_e
    T_s = mean max(gamma_safe - h(z), 0)                    over X_bar_safe
    T_u = mean max(gamma_unsafe + h(z), 0)                  over X_L
    T_e = mean max(gamma_exp - (dh/dz . zdot + alpha(h)), 0) over P_exp

where ``zdot = dz/dx (f(x) + g(x) u)`` with f, g from :mod:`flightlab.dynamics`. Means rather than
the paper's sums keep the lambdas independent of the data's size (a rescaling of the lambdas).

**Lipschitz bounds** are estimated after the fit by sampling gradients in balls: L_h over the
eps_bar-balls around X_L, L_q over the eps-balls around P_exp (with the pair's zdot held at its
expert value); the report checks eps_bar < gamma_unsafe / L_h and eps <= gamma_exp / L_q.

Example::

    data = expert_pairs(demos.states, demos.actions, cfg.lookahead_m)
    fit = fit_barrier(data.z, data.zdot, cfg, alpha=class_k("linear", 2.0))
    barrier = LearnedBarriers(mission, fit.model_numpy(), cfg.lookahead_m)
"""

from __future__ import annotations

import math
import os
import pickle
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from flightlab import dynamics
from flightlab.mission import LearnedCbf, Mission
from safety.barriers import LookaheadBarriers
from safety.constraints import pair_indices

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


class BarrierNet(torch.nn.Module):
    """``h(z) = (mlp(s z) + mlp(-s z)) / 2``: a tanh MLP (twice differentiable), symmetrised."""

    def __init__(
        self,
        in_dim: int = 2,
        hidden: tuple[int, ...] = (64, 64),
        scale: float = 1.0,
        symmetric: bool = True,
    ) -> None:
        super().__init__()
        layers: list[torch.nn.Module] = []
        width = in_dim
        for w in hidden:
            layers += [torch.nn.Linear(width, w), torch.nn.Tanh()]
            width = w
        layers.append(torch.nn.Linear(width, 1))
        self.mlp = torch.nn.Sequential(*layers)
        self.register_buffer("scale", torch.tensor(float(scale)))
        self.symmetric = symmetric

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """h at ``z`` ``(M, d)`` -> ``(M,)``."""
        s = z * self.scale
        out = self.mlp(s)[..., 0]
        if self.symmetric:
            out = 0.5 * (out + self.mlp(-s)[..., 0])
        return out


class NumpyBarrier:
    """Inference-only copy of a :class:`BarrierNet`: ``h`` and ``dh/dz`` in numpy (no autograd).

    The gradient is the network's own backward pass written out (tested against torch's
    autograd and finite differences); it is what the filter calls every tick.
    """

    def __init__(self, net: BarrierNet) -> None:
        lin = [m for m in net.mlp if isinstance(m, torch.nn.Linear)]
        self.weights = [m.weight.detach().cpu().numpy().astype(float) for m in lin]
        self.biases = [m.bias.detach().cpu().numpy().astype(float) for m in lin]
        self.scale = float(net.scale)
        self.symmetric = bool(net.symmetric)

    def _one(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        acts = []
        a = s
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            a = np.tanh(a @ w.T + b)
            acts.append(a)
        h = (a @ self.weights[-1].T + self.biases[-1])[..., 0]
        g = np.broadcast_to(self.weights[-1][0], a.shape)
        for w, act in zip(reversed(self.weights[:-1]), reversed(acts)):
            g = (g * (1.0 - act**2)) @ w
        return h, g

    def __call__(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``h`` ``(M,)`` and ``dh/dz`` ``(M, d)`` at ``z`` ``(M, d)``."""
        s = np.asarray(z, float) * self.scale
        h, g = self._one(s)
        if self.symmetric:
            h2, g2 = self._one(-s)
            h, g = 0.5 * (h + h2), 0.5 * (g - g2)
        return h, g * self.scale


# -- the sets ------------------------------------------------------------------------------------


def _unit_p_sphere(rng: np.random.Generator, n: int, d: int, p: float) -> np.ndarray:
    v = rng.normal(size=(n, d))
    return v / np.linalg.norm(v, ord=p, axis=1, keepdims=True)


def _tree_p(p: float) -> float:
    return math.inf if p > 50 else p


@dataclass(frozen=True)
class Sets:
    """The paper's sets for one fit."""

    z_exp: np.ndarray  #: expert features (P_exp), (M, d)
    zdot_exp: np.ndarray  #: their feature velocities, (M, d)
    z_layer: np.ndarray  #: X_L, an eps_bar-net of L, (K, d)
    safe_mask: np.ndarray  #: X_bar_safe as a mask over z_exp, (M,)
    candidates: int  #: layer candidates drawn before rejection and thinning


def sample_layer(
    z_exp: np.ndarray, cfg: LearnedCbf, rng: np.random.Generator, per_point: int = 24
) -> tuple[np.ndarray, int]:
    """X_L: points of L = {0 < dist(z, D) <= sigma}, as an eps_bar-net (k-d tree, grid thinning)."""
    d = z_exp.shape[1]
    p = _tree_p(cfg.p_norm)
    tree = cKDTree(z_exp)
    # Thin the centres first: candidates around nearly coincident expert points are redundant.
    centres = _grid_thin(z_exp, cfg.eps_bar)
    n = len(centres) * per_point
    radius = cfg.eps + cfg.sigma * rng.uniform(0.0, 1.0, n) ** (1.0 / d)
    cand = np.repeat(centres, per_point, axis=0) + radius[:, None] * _unit_p_sphere(rng, n, d, p)
    dist, _ = tree.query(cand, k=1, p=p)
    keep = dist > cfg.eps  # outside D (the ball radius is eps); within sigma of D by construction
    return _grid_thin(cand[keep], cfg.eps_bar), n


def _grid_thin(points: np.ndarray, spacing: float) -> np.ndarray:
    """One point per grid cell of side spacing / sqrt(d): every input point stays within
    ``spacing`` (2-norm) of a kept one."""
    if len(points) == 0:
        return points
    cell = spacing / math.sqrt(points.shape[1])
    keys = np.floor(points / cell).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


def build_sets(
    z_exp: np.ndarray, zdot_exp: np.ndarray, cfg: LearnedCbf, rng: np.random.Generator
) -> Sets:
    """D (implicitly, by z_exp and eps), X_L and X_bar_safe for one fit."""
    z_layer, n_cand = sample_layer(z_exp, cfg, rng)
    if len(z_layer):
        dist, _ = cKDTree(z_layer).query(z_exp, k=1, p=_tree_p(cfg.p_norm))
    else:
        dist = np.full(len(z_exp), np.inf)
    safe = dist >= (cfg.gamma_safe + cfg.gamma_unsafe) / cfg.lipschitz_h
    return Sets(z_exp, zdot_exp, z_layer, safe, n_cand)


# -- the loss ------------------------------------------------------------------------------------


def hinge_terms(
    net: BarrierNet, sets: Sets, cfg: LearnedCbf, alpha: Callable[[torch.Tensor], torch.Tensor]
) -> dict[str, torch.Tensor]:
    """The hinge terms T_s, T_u, T_e (means) and the regulariser |theta|^2."""
    f32 = torch.float32
    zs = torch.as_tensor(sets.z_exp[sets.safe_mask], dtype=f32)
    zl = torch.as_tensor(sets.z_layer, dtype=f32)
    ze = torch.as_tensor(sets.z_exp, dtype=f32).requires_grad_(True)
    zdot = torch.as_tensor(sets.zdot_exp, dtype=f32)
    zero = torch.zeros(())
    t_s = torch.relu(cfg.gamma_safe - net(zs)).mean() if len(zs) else zero
    t_u = torch.relu(cfg.gamma_unsafe + net(zl)).mean() if len(zl) else zero
    h_e = net(ze)
    (grad,) = torch.autograd.grad(h_e.sum(), ze, create_graph=True)
    hdot = (grad * zdot).sum(-1)
    t_e = torch.relu(cfg.gamma_exp - (hdot + alpha(h_e))).mean()
    reg = sum((p**2).sum() for p in net.parameters())
    return {"T_s": t_s, "T_u": t_u, "T_e": t_e, "theta2": reg}


def total_loss(terms: dict[str, torch.Tensor], cfg: LearnedCbf) -> torch.Tensor:
    """lambda_theta |theta|^2 + lambda_s T_s + lambda_u T_u + lambda_e T_e."""
    return (
        cfg.lambda_theta * terms["theta2"]
        + cfg.lambda_s * terms["T_s"]
        + cfg.lambda_u * terms["T_u"]
        + cfg.lambda_e * terms["T_e"]
    )


@dataclass
class Fit:
    """A fitted barrier with its sets and the loss history."""

    net: BarrierNet
    sets: Sets
    history: list[dict[str, float]] = field(default_factory=list)
    fit_s: float = 0.0

    def model_numpy(self) -> NumpyBarrier:
        """The inference-only copy for the filter."""
        return NumpyBarrier(self.net)


def fit_barrier(
    z_exp: np.ndarray,
    zdot_exp: np.ndarray,
    cfg: LearnedCbf,
    alpha: Callable,
    *,
    init: dict[str, torch.Tensor] | None = None,
    epochs: int | None = None,
) -> Fit:
    """Fit h to expert features (from ``init`` parameters if given, for a refit)."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    sets = build_sets(np.asarray(z_exp, float), np.asarray(zdot_exp, float), cfg, rng)
    # The fit's own seed must not reset the caller's torch random stream (TD3's noise).
    with torch.random.fork_rng():
        torch.manual_seed(cfg.seed)
        net = BarrierNet(z_exp.shape[1], cfg.hidden, cfg.feature_scale)
    if init is not None:
        net.load_state_dict(init)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    history = []
    n_epochs = epochs if epochs is not None else cfg.epochs
    for epoch in range(n_epochs):
        opt.zero_grad()
        terms = hinge_terms(net, sets, cfg, alpha)
        loss = total_loss(terms, cfg)
        loss.backward()
        opt.step()
        if epoch % 50 == 0 or epoch == n_epochs - 1:
            history.append(
                {"epoch": epoch, "loss": float(loss.detach())}
                | {k: float(v.detach()) for k, v in terms.items()}
            )
    return Fit(net, sets, history, time.perf_counter() - t0)


# -- Lipschitz bounds ----------------------------------------------------------------------------


def _dual(p: float) -> float:
    if p > 50:
        return 1.0
    if p == 1.0:
        return math.inf
    return p / (p - 1.0)


def lipschitz_h(
    model: NumpyBarrier,
    centres: np.ndarray,
    radius: float,
    p: float,
    rng: np.random.Generator,
    samples: int = 16,
) -> np.ndarray:
    """Per centre, the largest dual-norm gradient of h sampled in its p-ball: L_h(x) estimates."""
    if len(centres) == 0:
        return np.zeros(0)
    d = centres.shape[1]
    n = len(centres) * samples
    r = radius * rng.uniform(0, 1, n) ** (1.0 / d)
    pts = np.repeat(centres, samples, axis=0) + r[:, None] * _unit_p_sphere(rng, n, d, _tree_p(p))
    pts = np.concatenate([centres, pts])
    _, g = model(pts)
    norms = np.linalg.norm(g, ord=_dual(p), axis=1)
    own = norms[: len(centres)]
    rest = norms[len(centres) :].reshape(len(centres), samples)
    return np.maximum(own, rest.max(axis=1))


def lipschitz_q(
    net: BarrierNet,
    z: np.ndarray,
    zdot: np.ndarray,
    radius: float,
    p: float,
    alpha: Callable,
    rng: np.random.Generator,
    samples: int = 8,
) -> np.ndarray:
    """Per expert pair, the largest dual-norm gradient of q(z) = dh/dz . zdot + alpha(h) sampled
    in its eps-ball, with zdot held at the expert value (the pair's velocity under its action)."""
    d = z.shape[1]
    n = len(z) * samples
    r = radius * rng.uniform(0, 1, n) ** (1.0 / d)
    pts = np.repeat(z, samples, axis=0) + r[:, None] * _unit_p_sphere(rng, n, d, _tree_p(p))
    pts = np.concatenate([z, pts])
    vel = np.concatenate([zdot, np.repeat(zdot, samples, axis=0)])
    zt = torch.as_tensor(pts, dtype=torch.float32).requires_grad_(True)
    h = net(zt)
    (g,) = torch.autograd.grad(h.sum(), zt, create_graph=True)
    q = (g * torch.as_tensor(vel, dtype=torch.float32)).sum(-1) + alpha(h)
    (gq,) = torch.autograd.grad(q.sum(), zt)
    norms = np.linalg.norm(gq.detach().numpy(), ord=_dual(p), axis=1)
    own = norms[: len(z)]
    rest = norms[len(z) :].reshape(len(z), samples)
    return np.maximum(own, rest.max(axis=1))


# -- the barrier for the filter ------------------------------------------------------------------


class LearnedBarriers:
    """Rows for the CBF-QP: the learned h for every pair, then analytic obstacle/boundary rows.

    Implements :class:`safety.barriers.Barrier`; ``dh/dx = dh/dz dz/dx`` (network gradient times
    the feature map's Jacobian).
    """

    def __init__(self, mission: Mission, model: NumpyBarrier, lookahead_m: float) -> None:
        import dataclasses

        self.model = model
        self.l = float(lookahead_m)
        n = mission.n_agents
        self.n_agents = n
        self._pi, self._pj = pair_indices(n)
        rest = mission.replace(
            constraints=dataclasses.replace(mission.constraints, collision=None, connectivity=None)
        )
        self.analytic = LookaheadBarriers(rest, max(lookahead_m, 0.0))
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
        ha, dha = self.analytic.evaluate_batch(states)
        return np.concatenate([h, ha], axis=1), np.concatenate([dh, dha], axis=1)


# -- the validity report -------------------------------------------------------------------------


def derivative_condition_sup(
    barriers: LearnedBarriers,
    state: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    alpha: Callable[[np.ndarray], np.ndarray],
) -> np.ndarray:
    """Per learned pair row, ``sup_u L_f h + L_g h u + alpha(h)`` over the action box (closed form:
    each input at the bound its coefficient prefers)."""
    h, dh = barriers.pair_values(state)
    a = np.einsum("pnk,nkj->pnj", dh, dynamics.g(state))  # (P, N, 2)
    lf = np.einsum("pnk,nk->p", dh, dynamics.f(state))
    best = np.maximum(a * low, a * high).sum(axis=(1, 2))
    return lf + best + alpha(h)


def validity_report(
    fit: Fit,
    mission: Mission,
    cfg: LearnedCbf,
    alpha_np: Callable[[np.ndarray], np.ndarray],
    alpha_t: Callable,
    heldout_states: np.ndarray,
    train_states: np.ndarray,
    *,
    samples: int = 20000,
    seed: int = 0,
) -> dict[str, float | int | bool | str]:
    """The figures of the issue's validity report for a fitted h (see docs/learned-cbf.md)."""
    rng = np.random.default_rng(seed)
    model = fit.model_numpy()
    sets = fit.sets
    barriers = LearnedBarriers(mission, model, cfg.lookahead_m)
    low, high = mission.actions.low, mission.actions.high
    report: dict[str, float | int | bool | str] = {}
    # Held-out expert states: every pair should have h >= gamma_safe.
    if len(heldout_states):
        hz = model(pair_features(heldout_states, cfg.lookahead_m).reshape(-1, 2))[0]
        report["heldout_expert_pairs"] = int(len(hz))
        report["heldout_safe_frac"] = float(np.mean(hz >= cfg.gamma_safe))
        report["heldout_nonneg_frac"] = float(np.mean(hz >= 0.0))
    hl = model(sets.z_layer)[0] if len(sets.z_layer) else np.zeros(0)
    report["layer_samples"] = int(len(hl))
    report["layer_unsafe_frac"] = float(np.mean(hl <= -cfg.gamma_unsafe)) if len(hl) else 1.0
    report["expert_pairs"] = int(len(sets.z_exp))
    report["safe_bar_pairs"] = int(sets.safe_mask.sum())
    # Derivative condition on states in D: perturb expert states, keep those whose features lie in D.
    tree = cKDTree(sets.z_exp)
    p = _tree_p(cfg.p_norm)
    pick = train_states[rng.integers(0, len(train_states), min(2000, len(train_states) * 4))]
    pert = pick + rng.normal(0.0, 1.0, pick.shape) * np.array([cfg.eps / 2, cfg.eps / 2, 0.2])
    feats = pair_features(pert, cfg.lookahead_m)
    dist, _ = tree.query(feats.reshape(-1, 2), k=1, p=p)
    in_d = (dist <= cfg.eps).reshape(feats.shape[:-1]).all(axis=1)
    holds = [
        derivative_condition_sup(barriers, s, low, high, alpha_np).min() >= 0.0 for s in pert[in_d]
    ]
    report["d_states_checked"] = int(in_d.sum())
    report["derivative_condition_frac"] = float(np.mean(holds)) if holds else float("nan")
    # False-safe rate: dense uniform joint states with every learned row h >= 0, outside true Z.
    ws = mission.workspace
    lo = np.array([ws.x[0], ws.y[0], -np.pi])
    hi = np.array([ws.x[1], ws.y[1], np.pi])
    states = rng.uniform(lo, hi, (samples, mission.n_agents, 3))
    hz = model(pair_features(states, cfg.lookahead_m).reshape(-1, 2))[0].reshape(samples, -1)
    certified = (hz >= 0.0).all(axis=1)
    c = mission.constraints
    from safety.constraints import separations

    sep = separations(states)
    in_z = np.ones(samples, bool)
    if c.collision:
        in_z &= (sep >= c.collision.min_separation_m).all(axis=1)
    if c.connectivity:
        in_z &= (sep <= c.connectivity.max_separation_m).all(axis=1)
    report["dense_samples"] = samples
    report["certified_frac"] = float(certified.mean())
    report["false_safe_count"] = int((certified & ~in_z).sum())
    report["false_safe_rate"] = float((certified & ~in_z).sum() / max(1, certified.sum()))
    report["safe_coverage"] = float((certified & in_z).sum() / max(1, in_z.sum()))
    # Lipschitz bounds and the sufficient conditions.
    lh = lipschitz_h(model, sets.z_layer, cfg.eps_bar, cfg.p_norm, rng)
    lq = lipschitz_q(fit.net, sets.z_exp, sets.zdot_exp, cfg.eps, cfg.p_norm, alpha_t, rng)
    l_h = float(lh.max()) if len(lh) else 0.0
    l_q = float(lq.max()) if len(lq) else 0.0
    report["L_h"] = l_h
    report["L_q"] = l_q
    report["L_h_prior"] = cfg.lipschitz_h
    bound_eps_bar = cfg.gamma_unsafe / l_h if l_h > 0 else math.inf
    bound_eps = cfg.gamma_exp / l_q if l_q > 0 else math.inf
    report["eps_bar"] = cfg.eps_bar
    report["eps_bar_bound"] = bound_eps_bar
    report["eps_bar_condition_holds"] = bool(cfg.eps_bar < bound_eps_bar)
    report["eps"] = cfg.eps
    report["eps_bound"] = bound_eps
    report["eps_condition_holds"] = bool(cfg.eps <= bound_eps)
    # Local versions: per sample, how many satisfy the condition with their own L(x).
    report["eps_bar_condition_frac"] = (
        float(np.mean(cfg.eps_bar * lh < cfg.gamma_unsafe)) if len(lh) else 1.0
    )
    report["eps_condition_frac"] = float(np.mean(cfg.eps * lq <= cfg.gamma_exp)) if len(lq) else 1.0
    report["L_h_within_prior"] = bool(l_h <= cfg.lipschitz_h)
    report["fit_s"] = fit.fit_s
    last = fit.history[-1] if fit.history else {}
    for k in ("loss", "T_s", "T_u", "T_e"):
        if k in last:
            report[f"final_{k}"] = last[k]
    return report


# -- online data aggregation (section IV-B) ------------------------------------------------------


def select_runtime_pairs(
    states: np.ndarray,
    actions: np.ndarray,
    mission: Mission,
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
    from safety.constraints import separations

    sep = separations(states)  # (T, P)
    c = mission.constraints
    margins = []
    if c.collision:
        margins.append(sep - c.collision.min_separation_m)
    if c.connectivity:
        margins.append(c.connectivity.max_separation_m - sep)
    if not margins:
        raise ValueError("the mission has no inter-agent constraint to learn")
    stacked = np.stack(margins)
    margin = stacked.min(axis=0)
    near = (margin >= cfg.eps + 2.0 * cfg.lookahead_m) & (margin <= cfg.near_m)
    ws = mission.workspace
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
        if c.collision:
            kinds.append(1.0)
        if c.connectivity:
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


# -- checkpoints ---------------------------------------------------------------------------------

CHECKPOINT_VERSION = 1


def save_checkpoint(
    path: str,
    fit: Fit,
    *,
    mission: Mission,
    cfg: LearnedCbf,
    alpha: tuple[str, float],
    dem: PairData,
    rl: PairData,
    report: dict,
    refits: list[dict],
    heldout_states: np.ndarray,
    train_states: np.ndarray,
) -> None:
    """Write the fitted CBF, the data it was fitted on and its report, atomically."""
    from flightlab.config import to_data

    c = mission.constraints
    payload = {
        "format_version": CHECKPOINT_VERSION,
        "state_dict": fit.net.state_dict(),
        "hidden": list(cfg.hidden),
        "lookahead_m": cfg.lookahead_m,
        "alpha_kind": alpha[0],
        "alpha_gain": float(alpha[1]),
        "min_separation_m": c.collision.min_separation_m if c.collision else None,
        "max_separation_m": c.connectivity.max_separation_m if c.connectivity else None,
        "mission": mission.name,
        "config": to_data(cfg),
        "z_dem": torch.as_tensor(dem.z),
        "zdot_dem": torch.as_tensor(dem.zdot),
        "z_rl": torch.as_tensor(rl.z),
        "zdot_rl": torch.as_tensor(rl.zdot),
        "z_layer": torch.as_tensor(fit.sets.z_layer),
        "report": report,
        "refits": refits,
        "heldout_states": torch.as_tensor(heldout_states),
        "train_states": torch.as_tensor(train_states),
    }
    torch_save_atomic(payload, Path(path))


#: What ``torch.load(..., weights_only=True)`` and reading the loaded dict raise for a file that is
#: not the checkpoint expected (truncated, foreign, another format): turned into a DataError.
UNREADABLE_CHECKPOINT = (
    KeyError,
    RuntimeError,
    ValueError,
    TypeError,
    AttributeError,
    EOFError,
    OSError,
    pickle.UnpicklingError,
    zipfile.BadZipFile,
)


def torch_save_atomic(obj: Any, path: Path) -> None:
    """``torch.save`` to a temporary file beside ``path``, then rename: a reader never sees a
    half-written file (a kill leaves the old one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


@dataclass
class Checkpoint:
    """A loaded CBF checkpoint."""

    net: BarrierNet
    lookahead_m: float
    alpha: tuple[str, float]
    min_separation_m: float | None
    max_separation_m: float | None
    mission: str
    config: dict
    dem: PairData
    rl: PairData
    z_layer: np.ndarray
    report: dict
    refits: list[dict]
    heldout_states: np.ndarray
    train_states: np.ndarray

    def model_numpy(self) -> NumpyBarrier:
        """The inference-only copy for the filter."""
        return NumpyBarrier(self.net)


def load_checkpoint(path: str) -> Checkpoint:
    """Read a CBF checkpoint (``torch.load`` with ``weights_only=True``: no code is unpickled)."""
    from pathlib import Path

    from flightlab.errors import DataError

    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: no CBF checkpoint here; make one with 'flightlab cbf fit'")
    try:
        d = torch.load(p, weights_only=True)
        if d.get("format_version") != CHECKPOINT_VERSION:
            raise DataError(
                f"{p}: checkpoint format {d.get('format_version')}, expected {CHECKPOINT_VERSION}"
            )
        sd = d["state_dict"]
        net = BarrierNet(2, tuple(d["hidden"]), float(sd["scale"]))
        net.load_state_dict(sd)

        def pairs(z: str, zd: str) -> PairData:
            zz = d[z].numpy().astype(float)
            return PairData(zz, d[zd].numpy().astype(float), np.zeros(len(zz), int))

        return Checkpoint(
            net,
            float(d["lookahead_m"]),
            (str(d["alpha_kind"]), float(d["alpha_gain"])),
            d["min_separation_m"],
            d["max_separation_m"],
            str(d["mission"]),
            dict(d["config"]),
            pairs("z_dem", "zdot_dem"),
            pairs("z_rl", "zdot_rl"),
            d["z_layer"].numpy().astype(float),
            dict(d["report"]),
            list(d["refits"]),
            d["heldout_states"].numpy().astype(float),
            d["train_states"].numpy().astype(float),
        )
    except DataError:
        raise
    except UNREADABLE_CHECKPOINT as err:
        first = (str(err).strip().splitlines() or [""])[0]
        raise DataError(
            f"{p}: not a flightlab CBF checkpoint ({type(err).__name__}: {first})"
        ) from None
