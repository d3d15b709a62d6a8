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

**Gradient.** :func:`hinge_terms` is the loss by autograd (dh/dz by a backward pass, then a
second backward through it): the reference. The fit itself takes the gradient from
:class:`FitChunks`, written out: dh/dz . zdot in forward mode beside h, the hinges' adjoints
by :func:`hinge_adjoints` (autograd's float32 operations, bit for bit, without its graph), one
backward pass by hand over the points whose hinge is active, in chunks that stay in cache
(tested equal to the reference's gradient).

Example::

    data = expert_pairs(demos.states, demos.actions, cfg.lookahead_m)
    fit = fit_barrier(data.z, data.zdot, cfg, alpha=TorchClassK("linear", 2.0))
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

    def linears(self) -> list[torch.nn.Linear]:
        """The MLP's linear layers, input first."""
        return [m for m in self.mlp if isinstance(m, torch.nn.Linear)]

    def to_numpy(self) -> NumpyBarrier:
        """The inference-only copy for the filter (numpy float64 of the weights)."""
        lin = self.linears()
        return NumpyBarrier(
            [m.weight.detach().cpu().numpy().astype(float) for m in lin],
            [m.bias.detach().cpu().numpy().astype(float) for m in lin],
            float(self.scale),
            bool(self.symmetric),
        )

    def load_numpy(self, model: NumpyBarrier) -> None:
        """Take the weights of ``model`` (of the same shape): a refit continues a checkpoint."""
        lin = self.linears()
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


@dataclass(frozen=True)
class TorchClassK:
    """The extended class-K function alpha of the fit, on float32 tensors, with the
    vector-Jacobian product that :class:`FitChunks`' written-out gradient needs
    (:func:`safety.cbf.class_k` is the filter's, on numpy arrays)."""

    kind: str  # "linear": gain h; "cubic": gain h^3
    gain: float

    def __post_init__(self) -> None:
        if self.kind not in ("linear", "cubic"):
            raise ValueError(f"unknown class-K function {self.kind!r}; known: linear, cubic")

    def __call__(self, h: torch.Tensor) -> torch.Tensor:
        return self.gain * h if self.kind == "linear" else self.gain * h**3

    def vjp(self, h: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """``g alpha'(h)`` by the float32 operations of autograd's backward through
        :meth:`__call__` (the product's, then the power's ``g (3 h^2)``)."""
        g = g * self.gain
        return g if self.kind == "linear" else g * (3.0 * h.pow(2.0))


def _hinges(
    values: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    safe: torch.Tensor,
    cfg: LearnedCbf,
    alpha: Callable[[torch.Tensor], torch.Tensor],
) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]:
    """The hinges per point of T_s, T_u and T_e (None for a term without points), from
    ``values`` = (h_e, hdot, h_l) of :func:`hinge_values`."""
    h_e, hdot, h_l = values
    return (
        torch.relu(cfg.gamma_safe - h_e[safe]) if bool(safe.any()) else None,
        torch.relu(cfg.gamma_unsafe + h_l) if len(h_l) else None,
        torch.relu(cfg.gamma_exp - (hdot + alpha(h_e))) if len(h_e) else None,
    )


def _means(hinges: tuple[torch.Tensor | None, ...]) -> dict[str, torch.Tensor]:
    zero = torch.zeros(())
    return {
        k: zero if r is None else r.mean()
        for k, r in zip(("T_s", "T_u", "T_e"), hinges, strict=True)
    }


def hinge_values(
    h_e: torch.Tensor,
    hdot: torch.Tensor,
    h_l: torch.Tensor,
    safe: torch.Tensor,
    cfg: LearnedCbf,
    alpha: Callable[[torch.Tensor], torch.Tensor],
) -> dict[str, torch.Tensor]:
    """T_s, T_u, T_e (means) from h at the expert features ``h_e`` with its rate ``hdot`` =
    dh/dz . zdot there, and h at the layer samples ``h_l``; ``safe`` marks X_bar_safe in the
    expert features (a subset of them: h there is ``h_e``'s)."""
    return _means(_hinges((h_e, hdot, h_l), safe, cfg, alpha))


def hinge_adjoints(
    h_e: torch.Tensor,
    hdot: torch.Tensor,
    h_l: torch.Tensor,
    safe: torch.Tensor,
    cfg: LearnedCbf,
    alpha: TorchClassK,
    weights: tuple[float, float, float],
) -> tuple[dict[str, torch.Tensor], tuple[torch.Tensor | None, ...]]:
    """:func:`hinge_values`, and the gradient of ``w_s T_s + w_u T_u + w_e T_e`` (``weights``)
    in ``h_e``, ``hdot`` and ``h_l`` (None where no term holds them): the float32 operations of
    autograd's backward pass through :func:`hinge_values`, without building its graph."""
    r_s, r_u, r_e = _hinges((h_e, hdot, h_l), safe, cfg, alpha)
    terms, one = _means((r_s, r_u, r_e)), torch.ones(())

    def of_hinge(r: torch.Tensor, w: float) -> torch.Tensor:
        # d (w mean(relu(x))) / dx: the product's, the mean's and the relu's backward
        return torch.ops.aten.threshold_backward((one * w).expand(len(r)) / len(r), r, 0)

    g_l = None if r_u is None else of_hinge(r_u, weights[1])
    g_e = g_d = None
    if r_e is not None:
        g_d = -of_hinge(r_e, weights[2])  # through gamma_exp - (hdot + alpha(h_e))
        g_e = alpha.vjp(h_e, g_d)
        if r_s is not None:  # through gamma_safe - h_e[safe]
            g_s = torch.zeros_like(h_e).index_put_((safe,), -of_hinge(r_s, weights[0]), True)
            g_e = g_s + g_e
    return terms, (g_e, g_d, g_l)


def hinge_terms(
    net: BarrierNet, sets: Sets, cfg: LearnedCbf, alpha: Callable[[torch.Tensor], torch.Tensor]
) -> dict[str, torch.Tensor]:
    """The hinge terms T_s, T_u, T_e (means) and the regulariser |theta|^2, differentiable in
    the network's parameters by autograd (the reference for :class:`FitChunks`)."""
    f32 = torch.float32
    safe = torch.as_tensor(sets.safe_mask, dtype=torch.bool)
    zl = torch.as_tensor(sets.z_layer, dtype=f32)
    # a fresh leaf on every call (sets may hold tensors)
    ze = torch.as_tensor(sets.z_exp, dtype=f32).detach().requires_grad_(True)
    zdot = torch.as_tensor(sets.zdot_exp, dtype=f32)
    h_e = net(ze)
    (grad,) = torch.autograd.grad(h_e.sum(), ze, create_graph=True)
    hdot = (grad * zdot).sum(-1)
    h_l = net(zl) if len(zl) else torch.zeros(0)
    reg = sum((p**2).sum() for p in net.parameters())
    return hinge_values(h_e, hdot, h_l, safe, cfg, alpha) | {"theta2": reg}


def total_loss(terms: dict[str, torch.Tensor], cfg: LearnedCbf) -> torch.Tensor:
    """lambda_theta |theta|^2 + lambda_s T_s + lambda_u T_u + lambda_e T_e."""
    return (
        cfg.lambda_theta * terms["theta2"]
        + cfg.lambda_s * terms["T_s"]
        + cfg.lambda_u * terms["T_u"]
        + cfg.lambda_e * terms["T_e"]
    )


# -- the loss's gradient, written out --------------------------------------------------------------


def _mlp_forward(
    ws: list[torch.Tensor], bs: list[torch.Tensor], x: torch.Tensor, xd: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor | None, list[tuple]]:
    """The tanh MLP's output ``(R,)`` at rows ``x`` ``(R, d)`` and, with tangents ``xd``, its
    directional derivative along them (forward mode), with what :func:`_mlp_backward` needs."""
    cache: list[tuple] = []
    for w, b in zip(ws[:-1], bs[:-1], strict=True):
        t = _tanh_(torch.addmm(b, x, w.t()))
        ad = None if xd is None else xd @ w.t()
        cache.append((x, xd, t, ad))
        x, xd = t, None if xd is None else _tanh_backward(ad, t)
    cache.append((x, xd))
    out = torch.addmm(bs[-1], x, ws[-1].t())[:, 0]
    outd = None if xd is None else (xd @ ws[-1].t())[:, 0]
    return out, outd, cache


def _mlp_backward(
    ws: list[torch.Tensor],
    cache: list[tuple],
    g: torch.Tensor,
    gd: torch.Tensor | None,
    dws: list[torch.Tensor],
    dbs: list[torch.Tensor],
) -> None:
    """Add to ``dws``, ``dbs`` the gradient of ``g . out + gd . outd`` (:func:`_mlp_forward`):
    for a layer ``t = tanh(a)`` with tangent ``td = (1 - t^2) ad``, the adjoints are
    ``delta_ad = (1 - t^2) delta_td`` and ``delta_a = (1 - t^2) (delta_t - 2 t ad delta_td)``."""
    x, xd = cache[-1]
    g, gd = g[:, None], None if gd is None else gd[:, None]
    dws[-1].addmm_(g.t(), x)
    dbs[-1].add_(g.sum(0))
    dt = g @ ws[-1]
    dtd = None
    if gd is not None:
        dws[-1].addmm_(gd.t(), xd)
        dtd = gd @ ws[-1]
    for k in range(len(ws) - 2, -1, -1):
        x, xd, t, ad = cache[k]
        if dtd is None:
            da, dad = _tanh_backward(dt, t), None
        else:
            da = _tanh_backward(torch.addcmul(dt, t * ad, dtd, value=-2.0), t)
            dad = _tanh_backward(dtd, t)
        dws[k].addmm_(da.t(), x)
        dbs[k].add_(da.sum(0))
        if dad is not None:
            dws[k].addmm_(dad.t(), xd)
        if k:
            dt = da @ ws[k]
            dtd = None if dad is None else dad @ ws[k]


def _tanh_(a: torch.Tensor) -> torch.Tensor:
    """tanh(a) as 2 sigmoid(2 a) - 1, in place: torch's float32 sigmoid takes about a third of
    the time of its tanh on this core, where tanh was a quarter of an epoch (within 2e-7 of
    torch.tanh)."""
    return a.mul_(2.0).sigmoid_().mul_(2.0).sub_(1.0)


#: ``_tanh_backward(v, t) = (1 - t^2) v``: tanh's derivative at ``t = tanh(a)`` times ``v``, in
#: one pass over the rows.
_tanh_backward = torch.ops.aten.tanh_backward


def _branches(net: BarrierNet, z: torch.Tensor) -> torch.Tensor:
    """The MLP's input rows for ``z``: ``s z`` and, for a symmetric net, ``-s z`` below them."""
    s = z * net.scale
    return torch.cat([s, -s]) if net.symmetric else s


def _barrier_forward(
    net: BarrierNet, z: torch.Tensor, zdot: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor | None, list[tuple]]:
    """h ``(M,)`` at ``z`` and, with ``zdot``, dh/dz . zdot (the forward mode of
    :meth:`BarrierNet.forward`), with the cache for :func:`_barrier_backward`."""
    ws, bs = _params(net)
    xd = None if zdot is None else _branches(net, zdot)
    out, outd, cache = _mlp_forward(ws, bs, _branches(net, z), xd)
    if not net.symmetric:
        return out, outd, cache
    n = len(z)
    h = 0.5 * (out[:n] + out[n:])
    return h, None if outd is None else 0.5 * (outd[:n] + outd[n:]), cache


def _barrier_backward(
    net: BarrierNet,
    cache: list[tuple],
    g: torch.Tensor,
    gd: torch.Tensor | None,
    dws: list[torch.Tensor],
    dbs: list[torch.Tensor],
) -> None:
    """Add the gradient of ``g . h + gd . hdot`` (:func:`_barrier_forward`) to ``dws``, ``dbs``."""
    if net.symmetric:
        g = torch.cat([g, g]) * 0.5
        gd = None if gd is None else torch.cat([gd, gd]) * 0.5
    _mlp_backward(_params(net)[0], cache, g, gd, dws, dbs)


def _params(net: BarrierNet) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    lin = net.linears()
    return [m.weight for m in lin], [m.bias for m in lin]


#: Expert features (and as many layer samples) per chunk of :class:`FitChunks`: the
#: intermediates of a chunk (about 1 MB each) stay in the core's cache, where those of a refit's
#: 20,000 features do not.
FIT_CHUNK = 4096


class FitChunks:
    """The loss of :func:`hinge_terms` and its gradient in the network's parameters, written out
    (forward mode for dh/dz . zdot, then one backward pass by hand) in place of autograd's double
    backward, over chunks of ``size`` expert features and ``size`` layer samples (float32
    tensors, built once per fit), each weighted by its share of X_bar_safe, X_L and P_exp.

    The backward pass runs over the points whose hinge is active alone (an inactive hinge has a
    zero gradient), with the forward pass redone on them; the rate's tangent only where T_e's
    hinge is active. On the last refit of an obstacles run, about one point in four was active
    and one in fifty needed the tangent. Tested equal to autograd's gradient of
    :func:`total_loss` over the whole sets."""

    def __init__(self, sets: Sets, size: int = FIT_CHUNK) -> None:
        f32 = torch.float32
        ze = torch.as_tensor(sets.z_exp, dtype=f32)
        zdot = torch.as_tensor(sets.zdot_exp, dtype=f32)
        zl = torch.as_tensor(sets.z_layer, dtype=f32)
        safe = torch.as_tensor(sets.safe_mask, dtype=torch.bool)
        n_exp, n_layer, n_safe = len(ze), len(zl), int(safe.sum())
        #: ``(chunk, share of T_s, share of T_u, share of T_e)`` per chunk.
        self.parts: list[tuple[Sets, float, float, float]] = []
        for i in range(0, max(n_exp, n_layer, 1), size):
            part = Sets(
                ze[i : i + size], zdot[i : i + size], zl[i : i + size], safe[i : i + size], 0
            )
            self.parts.append(
                (
                    part,
                    int(part.safe_mask.sum()) / n_safe if n_safe else 0.0,
                    len(part.z_layer) / n_layer if n_layer else 0.0,
                    len(part.z_exp) / n_exp if n_exp else 0.0,
                )
            )

    @torch.no_grad()
    def backward(
        self, net: BarrierNet, cfg: LearnedCbf, alpha: TorchClassK
    ) -> dict[str, torch.Tensor]:
        """Set ``net``'s ``.grad`` to the gradient of :func:`total_loss` over the whole sets;
        returns the whole sets' terms and ``loss``."""
        ws, bs = _params(net)
        dws = [torch.zeros_like(w) for w in ws]
        dbs = [torch.zeros_like(b) for b in bs]
        theta2 = sum((p**2).sum() for p in net.parameters())
        total = {"T_s": 0.0, "T_u": 0.0, "T_e": 0.0}
        for part, w_s, w_u, w_e in self.parts:
            h_e, hdot, _ = _barrier_forward(net, part.z_exp, part.zdot_exp)
            h_l, _, _ = _barrier_forward(net, part.z_layer, None)
            # The hinges' adjoints on the per-point values, then the network's by hand.
            weights = (cfg.lambda_s * w_s, cfg.lambda_u * w_u, cfg.lambda_e * w_e)
            terms, (g_e, g_d, g_l) = hinge_adjoints(
                h_e, hdot, h_l, part.safe_mask, cfg, alpha, weights
            )
            if g_e is None and g_l is None:  # a chunk without points
                continue
            for k, w in (("T_s", w_s), ("T_u", w_u), ("T_e", w_e)):
                total[k] += w * float(terms[k])
            if len(h_e):
                g_e, g_d = _or_zeros(g_e, h_e), _or_zeros(g_d, h_e)
                rate = g_d != 0  # T_e's hinge is active: the rate's tangent is needed
                _active_backward(net, part.z_exp, part.zdot_exp, rate, g_e, g_d, dws, dbs)
                _active_backward(net, part.z_exp, None, (g_e != 0) & ~rate, g_e, None, dws, dbs)
            if len(h_l) and g_l is not None:
                _active_backward(net, part.z_layer, None, g_l != 0, g_l, None, dws, dbs)
        for p, grad in zip([*ws, *bs], [*dws, *dbs], strict=True):
            p.grad = grad.add_(p, alpha=2.0 * cfg.lambda_theta)
        out = {k: torch.tensor(v) for k, v in total.items()} | {"theta2": theta2}
        out["loss"] = total_loss(out, cfg)
        return out


def _active_backward(
    net: BarrierNet,
    z: torch.Tensor,
    zdot: torch.Tensor | None,
    rows: torch.Tensor,
    g: torch.Tensor,
    gd: torch.Tensor | None,
    dws: list[torch.Tensor],
    dbs: list[torch.Tensor],
) -> None:
    """:func:`_barrier_backward` of ``g . h + gd . hdot`` over the ``rows`` (a mask) alone, the
    forward pass redone on them (the other rows' adjoints are zero)."""
    idx = rows.nonzero()[:, 0]
    if not len(idx):
        return
    _, _, cache = _barrier_forward(net, z[idx], None if zdot is None else zdot[idx])
    _barrier_backward(net, cache, g[idx], None if gd is None else gd[idx], dws, dbs)


def _or_zeros(g: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    return torch.zeros_like(like) if g is None else g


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
    alpha: TorchClassK,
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
    chunks = FitChunks(sets)
    for epoch in range(n_epochs):
        opt.zero_grad()
        terms = chunks.backward(net, cfg, alpha)
        opt.step()
        if epoch % 50 == 0 or epoch == n_epochs - 1:
            loss = terms.pop("loss")
            history.append(
                {"epoch": epoch, "loss": float(loss)} | {k: float(v) for k, v in terms.items()}
            )
    return Fit(net, sets, history, time.perf_counter() - t0)
