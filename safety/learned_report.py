"""The validity report of a fitted CBF, with its Lipschitz bounds (the paper's section IV-C).

**Lipschitz bounds** are estimated after the fit by sampling gradients in balls: L_h over the
eps_bar-balls around X_L, L_q over the eps-balls around P_exp (with the pair's zdot held at its
expert value); the report checks eps_bar < gamma_unsafe / L_h and eps <= gamma_exp / L_q, and
measures on dense samples how often h certifies a state outside the true safe zone. torch (for
the gradient of q) and scipy (k-d trees); see docs/learned-cbf.md for the figures.

Example::

    report = validity_report(fit, mission.zone, mission.actions, cfg, class_k("linear", 2.0),
                             alpha_torch, heldout_states, train_states)
    report["false_safe_rate"], report["eps_condition_holds"]
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from scipy.spatial import cKDTree

from flightlab import dynamics
from flightlab.mission import Actions, ZoneSpec
from flightlab.settings.learning import LearnedCbf
from safety.constraints import separations
from safety.learned import LearnedBarriers, NumpyBarrier, pair_features
from safety.learned_fit import BarrierNet, Fit, tree_p, unit_p_sphere

# -- Lipschitz bounds ----------------------------------------------------------------------------

#: Points per autograd graph in :func:`lipschitz_q`.
Q_CHUNK = 8192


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
    pts = np.repeat(centres, samples, axis=0) + r[:, None] * unit_p_sphere(rng, n, d, tree_p(p))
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
    pts = np.repeat(z, samples, axis=0) + r[:, None] * unit_p_sphere(rng, n, d, tree_p(p))
    pts = np.concatenate([z, pts])
    vel = np.concatenate([zdot, np.repeat(zdot, samples, axis=0)])
    norms = np.empty(len(pts))
    # In chunks whose graph stays in the core's cache: 2.3x faster at 10^5 points than one
    # graph, the same values (the rows are independent).
    for i in range(0, len(pts), Q_CHUNK):
        zt = torch.as_tensor(pts[i : i + Q_CHUNK], dtype=torch.float32).requires_grad_(True)
        h = net(zt)
        (g,) = torch.autograd.grad(h.sum(), zt, create_graph=True)
        v = torch.as_tensor(vel[i : i + Q_CHUNK], dtype=torch.float32)
        q = (g * v).sum(-1) + alpha(h)
        (gq,) = torch.autograd.grad(q.sum(), zt)
        norms[i : i + Q_CHUNK] = np.linalg.norm(gq.detach().numpy(), ord=_dual(p), axis=1)
    own = norms[: len(z)]
    rest = norms[len(z) :].reshape(len(z), samples)
    return np.maximum(own, rest.max(axis=1))


# -- the validity report -------------------------------------------------------------------------


def derivative_condition_sup(
    barriers: LearnedBarriers,
    states: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    alpha: Callable[[np.ndarray], np.ndarray],
) -> np.ndarray:
    """Per joint state ``(E, N, 3)`` and learned pair row, ``sup_u L_f h + L_g h u + alpha(h)``
    over the action box ``[low, high]`` per agent: ``(E, P)`` (closed form: each input at the
    bound its coefficient prefers)."""
    states = np.asarray(states, float)
    h, dh = barriers.pair_values_batch(states)  # (E, P), (E, P, N, 3)
    lf, lg = dynamics.lie_derivatives(dh, states)  # (E, P), (E, P, N, 2)
    best = np.maximum(lg * low, lg * high).sum(axis=(2, 3))
    return lf + best + alpha(h)


def validity_report(
    fit: Fit,
    zone: ZoneSpec,
    actions: Actions,
    cfg: LearnedCbf,
    alpha_np: Callable[[np.ndarray], np.ndarray],
    alpha_t: Callable,
    heldout_states: np.ndarray,
    train_states: np.ndarray,
    *,
    samples: int = 20000,
    seed: int = 0,
) -> dict[str, float | int | bool | str]:
    """The figures of the issue's validity report for a fitted h (see docs/learned-cbf.md), for
    the safe zone ``zone`` and inputs within ``actions``."""
    rng = np.random.default_rng(seed)
    model = fit.model_numpy()
    sets = fit.sets
    barriers = LearnedBarriers(zone, model, cfg.lookahead_m)
    low, high = actions.low, actions.high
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
    p = tree_p(cfg.p_norm)
    pick = train_states[rng.integers(0, len(train_states), min(2000, len(train_states) * 4))]
    pert = pick + rng.normal(0.0, 1.0, pick.shape) * np.array([cfg.eps / 2, cfg.eps / 2, 0.2])
    feats = pair_features(pert, cfg.lookahead_m)
    dist, _ = tree.query(feats.reshape(-1, 2), k=1, p=p)
    in_d = (dist <= cfg.eps).reshape(feats.shape[:-1]).all(axis=1)
    holds = derivative_condition_sup(barriers, pert[in_d], low, high, alpha_np).min(axis=1) >= 0.0
    report["d_states_checked"] = int(in_d.sum())
    report["derivative_condition_frac"] = float(np.mean(holds)) if len(holds) else float("nan")
    # False-safe rate: dense uniform joint states with every learned row h >= 0, outside true Z.
    ws = zone.workspace
    lo = np.array([ws.x[0], ws.y[0], -np.pi])
    hi = np.array([ws.x[1], ws.y[1], np.pi])
    states = rng.uniform(lo, hi, (samples, zone.n_agents, 3))
    hz = model(pair_features(states, cfg.lookahead_m).reshape(-1, 2))[0].reshape(samples, -1)
    certified = (hz >= 0.0).all(axis=1)
    sep = separations(states)
    in_z = np.ones(samples, bool)
    if zone.min_separation_m is not None:
        in_z &= (sep >= zone.min_separation_m).all(axis=1)
    if zone.max_separation_m is not None:
        in_z &= (sep <= zone.max_separation_m).all(axis=1)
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
