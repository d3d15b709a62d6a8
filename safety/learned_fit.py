"""Fitting the learned CBF h (the paper's sections III and IV-C): torch and scipy.

The feature map and the runtime barrier are ``safety/learned.py`` (numpy alone); this module
learns the network they evaluate.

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
Whether the fit meets the paper's sufficient conditions is ``safety/learned_report.py``.

Example::

    data = expert_pairs(demos.states, demos.actions, cfg.lookahead_m)
    fit = fit_barrier(data.z, data.zdot, cfg, alpha=class_k("linear", 2.0))
    barrier = LearnedBarriers(mission.zone, fit.model_numpy(), cfg.lookahead_m)
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial import cKDTree

from flightlab.settings.learning import LearnedCbf
from safety.learned import NumpyBarrier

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

    def to_numpy(self) -> NumpyBarrier:
        """The inference-only copy for the filter (numpy float64 of the weights)."""
        lin = [m for m in self.mlp if isinstance(m, torch.nn.Linear)]
        return NumpyBarrier(
            [m.weight.detach().cpu().numpy().astype(float) for m in lin],
            [m.bias.detach().cpu().numpy().astype(float) for m in lin],
            float(self.scale),
            bool(self.symmetric),
        )

    def load_numpy(self, model: NumpyBarrier) -> None:
        """Take the weights of ``model`` (of the same shape): a refit continues a checkpoint."""
        lin = [m for m in self.mlp if isinstance(m, torch.nn.Linear)]
        if [tuple(m.weight.shape) for m in lin] != [w.shape for w in model.weights]:
            raise ValueError(
                f"the network's layers {[tuple(m.weight.shape) for m in lin]} differ from the "
                f"model's {[w.shape for w in model.weights]}"
            )
        with torch.no_grad():
            for m, w, b in zip(lin, model.weights, model.biases):
                m.weight.copy_(torch.as_tensor(w))
                m.bias.copy_(torch.as_tensor(b))
            self.scale.fill_(model.scale)
        self.symmetric = model.symmetric


# -- the sets ------------------------------------------------------------------------------------


def unit_p_sphere(rng: np.random.Generator, n: int, d: int, p: float) -> np.ndarray:
    """``n`` random points of the unit ``p``-sphere in ``d`` dimensions, ``(n, d)``."""
    v = rng.normal(size=(n, d))
    return v / np.linalg.norm(v, ord=p, axis=1, keepdims=True)


def tree_p(p: float) -> float:
    """The ``p`` a k-d tree takes for the p-norm (a large ``p``: the max norm)."""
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
    p = tree_p(cfg.p_norm)
    tree = cKDTree(z_exp)
    # Thin the centres first: candidates around nearly coincident expert points are redundant.
    centres = _grid_thin(z_exp, cfg.eps_bar)
    n = len(centres) * per_point
    radius = cfg.eps + cfg.sigma * rng.uniform(0.0, 1.0, n) ** (1.0 / d)
    cand = np.repeat(centres, per_point, axis=0) + radius[:, None] * unit_p_sphere(rng, n, d, p)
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
        dist, _ = cKDTree(z_layer).query(z_exp, k=1, p=tree_p(cfg.p_norm))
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
    safe = torch.as_tensor(sets.safe_mask, dtype=torch.bool)
    zl = torch.as_tensor(sets.z_layer, dtype=f32)
    ze = torch.as_tensor(sets.z_exp, dtype=f32).requires_grad_(True)
    zdot = torch.as_tensor(sets.zdot_exp, dtype=f32)
    zero = torch.zeros(())
    h_e = net(ze)
    # X_bar_safe is a subset of the expert features: h there is h_e's, one forward pass for both
    # (on a refit it is most or all of them).
    t_s = torch.relu(cfg.gamma_safe - h_e[safe]).mean() if bool(safe.any()) else zero
    t_u = torch.relu(cfg.gamma_unsafe + net(zl)).mean() if len(zl) else zero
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
        return self.net.to_numpy()


def fit_barrier(
    z_exp: np.ndarray,
    zdot_exp: np.ndarray,
    cfg: LearnedCbf,
    alpha: Callable,
    *,
    init: NumpyBarrier | None = None,
    epochs: int | None = None,
) -> Fit:
    """Fit h to expert features (from the weights of ``init`` if given, for a refit)."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    sets = build_sets(np.asarray(z_exp, float), np.asarray(zdot_exp, float), cfg, rng)
    # The fit's own seed must not reset the caller's torch random stream (TD3's noise).
    with torch.random.fork_rng():
        torch.manual_seed(cfg.seed)
        net = BarrierNet(z_exp.shape[1], cfg.hidden, cfg.feature_scale)
    if init is not None:
        net.load_numpy(init)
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
