"""TD3 (Fujimoto et al., 2018), written to read like a reference implementation.

Twin critics with the minimum target, target policy smoothing with clipped Gaussian noise,
delayed policy and target updates, exploration noise. Actions live in ``[-1, 1]^(2N)`` inside the
learner and are mapped to the mission's bounds at the edge (:func:`to_action`).

The replay buffer stores the action actually **executed** after the safety chain, and the
policy's proposal beside it. By default (``td3.learn_from: executed``) the critic learns Q of the
executed action: the transition (s, a, r, s') happened under it, so Q(s, a) is the plain
environment's value, shared by every arm and valid for data recorded on real vehicles whatever
chain flew them. The proposal is kept for diagnostics (how often and how far the chain overrides
the policy) and as the alternative ``learn_from: proposed``, which treats the chain as part of the
environment (Q of what the policy asked for; the actor's gradient is then taken where the critic
has data, at the cost of a Q that holds only for that chain).

Example::

    agent = TD3(obs_dim, act_dim, TD3Config())
    metrics = agent.update(buffer.sample(256, rng))    # {"losses/qf1_loss": ..., ...}
    actor = agent.inference_actor()                    # numpy, cheap per tick
"""

from __future__ import annotations

import copy
import math
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from flightlab.mission import TD3Config


class Batch(NamedTuple):
    """A mini-batch of transitions (torch tensors, float32)."""

    obs: torch.Tensor
    action: torch.Tensor  # executed, in [-1, 1]
    reward: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor  # 1.0 where s' is terminal (no bootstrap); truncation is not


class ReplayBuffer:
    """A ring buffer of transitions, numpy-backed."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        self.capacity = int(capacity)
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, act_dim), np.float32)
        self.proposed = np.zeros((capacity, act_dim), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, np.float32)
        self.pos = 0
        self.full = False

    def __len__(self) -> int:
        return self.capacity if self.full else self.pos

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        proposed: np.ndarray,
        reward: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        """Add a batch of transitions (leading dimension: environments)."""
        for k in range(len(obs)):
            i = self.pos
            self.obs[i], self.action[i], self.proposed[i] = obs[k], action[k], proposed[k]
            self.reward[i], self.next_obs[i], self.terminated[i] = (
                reward[k],
                next_obs[k],
                terminated[k],
            )
            self.pos = (self.pos + 1) % self.capacity
            self.full = self.full or self.pos == 0

    def sample(self, n: int, rng: np.random.Generator, action: str = "executed") -> Batch:
        """A uniform mini-batch; ``action``: which stored action fills ``Batch.action``
        (``executed`` or ``proposed``)."""
        idx = rng.integers(0, len(self), n)
        t = torch.from_numpy
        return Batch(
            t(self.obs[idx]),
            t((self.action if action == "executed" else self.proposed)[idx]),
            t(self.reward[idx]),
            t(self.next_obs[idx]),
            t(self.terminated[idx]),
        )

    def state_dict(self) -> dict:
        """Arrays (as tensors, loadable with ``weights_only=True``) and position."""
        n = len(self)
        arrays = ("obs", "next_obs", "action", "proposed", "reward", "terminated")
        out: dict = {k: torch.from_numpy(getattr(self, k)[:n].copy()) for k in arrays}
        return out | {"pos": self.pos, "full": self.full}

    def load_state_dict(self, d: dict) -> None:
        """Restore from :meth:`state_dict`."""
        n = len(d["obs"])
        if n > self.capacity or tuple(d["obs"].shape[1:]) != self.obs.shape[1:]:
            raise ValueError(
                f"a buffer of {n} x {tuple(d['obs'].shape[1:])} does not fit "
                f"{self.capacity} x {self.obs.shape[1:]}"
            )
        for key in ("obs", "next_obs", "action", "proposed", "reward", "terminated"):
            v = d[key]
            getattr(self, key)[:n] = v.numpy() if isinstance(v, torch.Tensor) else v
        self.pos, self.full = int(d["pos"]), bool(d["full"])


def mlp(sizes: list[int], out_act: nn.Module | None = None) -> nn.Sequential:
    """Linear layers with ReLU between them."""
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-2], sizes[1:-1]):
        layers += [nn.Linear(a, b), nn.ReLU()]
    layers.append(nn.Linear(sizes[-2], sizes[-1]))
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Deterministic policy: observation -> action in [-1, 1]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.net = mlp([obs_dim, *hidden, act_dim], nn.Tanh())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The action for ``obs``."""
        return self.net(obs)


class TwinCritic(nn.Module):
    """Both critics in one module: their weights are stacked and evaluated with batched matmuls,
    which halves the per-operation overhead that dominates at these sizes."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        sizes = [obs_dim + act_dim, *hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in zip(sizes[:-1], sizes[1:]):
            w = torch.empty(2, a, b)
            bias = torch.empty(2, 1, b)
            for k in range(2):  # the same initialisation as two nn.Linear layers
                lin = nn.Linear(a, b)
                w[k] = lin.weight.detach().T
                bias[k, 0] = lin.bias.detach()
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(bias))

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``(2, B)``: Q1 and Q2 of the batch."""
        x = torch.cat([obs, action], dim=-1).unsqueeze(0).expand(2, -1, -1)
        n = len(self.weights)
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x, w)
            if k < n - 1:
                x = torch.relu(x)
        return x[..., 0]

    def q1(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``(B,)``: Q1 alone (the actor's objective needs no Q2)."""
        x = torch.cat([obs, action], dim=-1)
        n = len(self.weights)
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.addmm(b[0], x, w[0])
            if k < n - 1:
                x = torch.relu(x)
        return x[..., 0]


def flatten_parameters(module: nn.Module) -> torch.Tensor:
    """Move ``module``'s parameters into one contiguous buffer and return it.

    Each parameter becomes a view of the buffer (same order as ``module.parameters()``), so an
    optimiser step or a soft target update is one operation on the buffer instead of one per
    parameter; ``state_dict``/``load_state_dict`` work as before.
    """
    params = list(module.parameters())
    flat = torch.cat([p.detach().reshape(-1) for p in params])
    offset = 0
    for p in params:
        n = p.numel()
        p.data = flat[offset : offset + n].view_as(p)
        offset += n
    return flat


def views_like(flat: torch.Tensor, params: list[torch.Tensor]) -> list[torch.Tensor]:
    """Views of ``flat`` shaped like ``params``, in order (for gradients written in place)."""
    out, offset = [], 0
    for p in params:
        out.append(flat[offset : offset + p.numel()].view_as(p))
        offset += p.numel()
    return out


class FlatAdam:
    """Adam (Kingma & Ba) over one flat parameter buffer (:func:`flatten_parameters`).

    The same arithmetic as ``torch.optim.Adam`` (no weight decay, no amsgrad; tested equal) in
    seven tensor operations per step, without its per-parameter Python machinery, which
    dominated an update at these network sizes. The gradient is passed in as one flat tensor.
    """

    def __init__(
        self,
        params: torch.Tensor,
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.params = params
        self.lr, (self.b1, self.b2), self.eps = lr, betas, eps
        self.m = torch.zeros_like(params)
        self.v = torch.zeros_like(params)
        self._denom = torch.empty_like(params)
        self.t = 0

    @torch.no_grad()
    def step(self, grad: torch.Tensor) -> None:
        """Apply one Adam step with the flat gradient ``grad``."""
        self.t += 1
        self.m.lerp_(grad, 1.0 - self.b1)
        self.v.mul_(self.b2).addcmul_(grad, grad, value=1.0 - self.b2)
        bc1 = 1.0 - self.b1**self.t
        bc2 = 1.0 - self.b2**self.t
        torch.sqrt(self.v, out=self._denom).div_(math.sqrt(bc2)).add_(self.eps)
        self.params.addcdiv_(self.m, self._denom, value=-self.lr / bc1)

    def state_dict(self) -> dict:
        """Moments and step count."""
        return {"m": self.m.clone(), "v": self.v.clone(), "t": self.t}

    def load_state_dict(self, d: dict) -> None:
        """Restore from :meth:`state_dict`."""
        with torch.no_grad():
            for dst, src in ((self.m, d["m"]), (self.v, d["v"])):
                if isinstance(src, (list, tuple)):  # written per parameter (older checkpoints)
                    src = torch.cat([x.reshape(-1) for x in src])
                dst.copy_(src)
        self.t = int(d["t"])


class TD3:
    """The learner: networks, targets, optimisers and :meth:`update`."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: TD3Config, seed: int = 0) -> None:
        torch.manual_seed(seed)
        self.cfg = cfg
        self.actor = Actor(obs_dim, act_dim, cfg.hidden)
        self.actor_target = copy.deepcopy(self.actor)
        self.critic = TwinCritic(obs_dim, act_dim, cfg.hidden)
        self.critic_target = copy.deepcopy(self.critic)
        for p in list(self.actor_target.parameters()) + list(self.critic_target.parameters()):
            p.requires_grad_(False)
        # Each network's parameters live in one flat buffer: Adam and the soft update are a few
        # operations on it, and the gradients are written straight into flat buffers too.
        self._actor_flat = flatten_parameters(self.actor)
        self._critic_flat = flatten_parameters(self.critic)
        self._actor_target_flat = flatten_parameters(self.actor_target)
        self._critic_target_flat = flatten_parameters(self.critic_target)
        self._actor_grad = torch.zeros_like(self._actor_flat)
        self._critic_grad = torch.zeros_like(self._critic_flat)
        self._actor_grad_views = views_like(self._actor_grad, list(self.actor.parameters()))
        self._critic_grad_views = views_like(self._critic_grad, list(self.critic.parameters()))
        self.actor_opt = FlatAdam(self._actor_flat, cfg.actor_lr)
        self.critic_opt = FlatAdam(self._critic_flat, cfg.critic_lr)
        self.n_updates = 0

    def target(self, batch: Batch) -> torch.Tensor:
        """y = r + gamma (1 - terminated) min_i Q'_i(s', pi'(s') + clip(N(0, sigma~), -c, c))."""
        cfg = self.cfg
        with torch.no_grad():
            noise = (torch.randn_like(batch.action) * cfg.policy_noise).clamp(
                -cfg.noise_clip, cfg.noise_clip
            )
            next_action = (actor_forward(self.actor_target, batch.next_obs) + noise).clamp(
                -1.0, 1.0
            )
            q_next = self.critic_target(batch.next_obs, next_action).min(dim=0).values
            return batch.reward + cfg.gamma * (1.0 - batch.terminated) * q_next

    def update(self, batch: Batch) -> dict[str, float]:
        """One critic update; every ``policy_delay``-th call also the actor and the targets.

        The gradients are the exact derivatives of the two losses below, written out layer by
        layer (:func:`critic_grads`, :func:`actor_grads`; tested equal to autograd's): at these
        network sizes building autograd's graph costs more than the arithmetic.

        - critic: sum over both critics of mean_b (Q_i(s, a) - y)^2, with y from :meth:`target`;
        - actor: -mean_b Q_1(s, pi(s)), gradients to the actor's weights only.
        """
        cfg = self.cfg
        y = self.target(batch)
        with torch.no_grad():
            _, per_critic, q = critic_grads(
                self.critic, batch.obs, batch.action, y, out=self._critic_grad_views
            )
            self.critic_opt.step(self._critic_grad)
            self.n_updates += 1
            metrics = {
                "losses/qf1_loss": float(per_critic[0]),
                "losses/qf2_loss": float(per_critic[1]),
                "values/qf1": float(q[0].mean()),
            }
            if self.n_updates % cfg.policy_delay == 0:
                _, actor_loss = actor_grads(
                    self.actor, self.critic, batch.obs, out=self._actor_grad_views
                )
                self.actor_opt.step(self._actor_grad)
                self.soft_update()
                metrics["losses/actor_loss"] = float(actor_loss)
        return metrics

    @torch.no_grad()
    def soft_update(self) -> None:
        """theta' <- tau theta + (1 - tau) theta' for the actor and the critics."""
        tau = self.cfg.tau
        self._actor_target_flat.lerp_(self._actor_flat, tau)
        self._critic_target_flat.lerp_(self._critic_flat, tau)

    def inference_actor(self) -> InferenceActor:
        """A numpy copy of the actor for the control loop."""
        return InferenceActor.from_actor(self.actor)

    def state_dict(self) -> dict:
        """Everything to resume: networks, targets, optimisers, counter."""
        return {
            "actor": self.actor.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "n_updates": self.n_updates,
        }

    def load_state_dict(self, d: dict) -> None:
        """Restore from :meth:`state_dict`."""
        self.actor.load_state_dict(d["actor"])
        self.actor_target.load_state_dict(d["actor_target"])
        self.critic.load_state_dict(d["critic"])
        self.critic_target.load_state_dict(d["critic_target"])
        self.actor_opt.load_state_dict(d["actor_opt"])
        self.critic_opt.load_state_dict(d["critic_opt"])
        self.n_updates = int(d["n_updates"])


def _linears(actor: Actor) -> list[nn.Linear]:
    return [m for m in actor.net if isinstance(m, nn.Linear)]


def actor_forward(actor: Actor, obs: torch.Tensor) -> torch.Tensor:
    """The actor's forward pass without module dispatch (the same arithmetic as ``actor(obs)``)."""
    lin = _linears(actor)
    x = obs
    for m in lin[:-1]:
        x = torch.addmm(m.bias, x, m.weight.t()).relu_()
    return torch.addmm(lin[-1].bias, x, lin[-1].weight.t()).tanh_()


@torch.no_grad()
def critic_grads(
    critic: TwinCritic,
    obs: torch.Tensor,
    action: torch.Tensor,
    y: torch.Tensor,
    out: list[torch.Tensor] | None = None,
) -> tuple[tuple[torch.Tensor, ...], torch.Tensor, torch.Tensor]:
    """Gradients of ``sum_i mean_b (Q_i(s, a) - y)^2`` to the critics' parameters, by hand.

    Returns ``(grads in critic.parameters() order, per-critic losses (2,), Q (2, B))``. The forward
    pass keeps each layer's input ``h_k``; backwards, with ``dz`` the loss's gradient to a layer's
    output: ``dW_k = h_k^T dz``, ``db_k = sum_b dz``, and the gradient to ``h_k`` is ``dz W_k^T``
    masked where the ReLU was off. With ``out`` (tensors shaped like the parameters) the
    gradients are written there.
    """
    n_batch = obs.shape[0]
    x = torch.cat([obs, action], dim=-1).unsqueeze(0).expand(2, -1, -1)
    inputs = [x]
    n = len(critic.weights)
    for k, (w, b) in enumerate(zip(critic.weights, critic.biases)):
        x = torch.baddbmm(b, x, w)
        if k < n - 1:
            x = x.relu_()
            inputs.append(x)
    q = x[..., 0]
    diff = q - y
    per_critic = (diff * diff).mean(dim=1)
    dz = (diff * (2.0 / n_batch)).unsqueeze(-1)
    grads = out if out is not None else [torch.empty_like(p) for p in critic.parameters()]
    for k in range(n - 1, -1, -1):
        h = inputs[k]
        torch.bmm(h.transpose(1, 2), dz, out=grads[k])
        torch.sum(dz, dim=1, keepdim=True, out=grads[n + k])
        if k > 0:
            # ReLU's backward: pass the gradient where the unit was on (h > 0).
            dz = torch.ops.aten.threshold_backward(
                torch.bmm(dz, critic.weights[k].transpose(1, 2)), h, 0.0
            )
    return tuple(grads), per_critic, q


@torch.no_grad()
def actor_grads(
    actor: Actor, critic: TwinCritic, obs: torch.Tensor, out: list[torch.Tensor] | None = None
) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
    """Gradients of ``-mean_b Q_1(s, pi(s))`` to the actor's parameters, by hand.

    Returns ``(grads in actor.parameters() order, loss)``. The gradient flows back through Q_1 to
    its action input (the critic's own gradients are not formed), through the tanh
    (``1 - a^2``) and the actor's layers as in :func:`critic_grads`.
    """
    n_batch, n_obs = obs.shape
    lin = _linears(actor)
    a_in = [obs]
    x = obs
    for m in lin[:-1]:
        x = torch.addmm(m.bias, x, m.weight.t()).relu_()
        a_in.append(x)
    action = torch.addmm(lin[-1].bias, x, lin[-1].weight.t()).tanh_()
    ws = [w[0] for w in critic.weights]
    bs = [b[0] for b in critic.biases]
    x = torch.cat([obs, action], dim=-1)
    c_in = [x]
    for k, (w, b) in enumerate(zip(ws, bs)):
        x = torch.addmm(b, x, w)
        if k < len(ws) - 1:
            x = x.relu_()
            c_in.append(x)
    loss = -x.mean()
    dz = torch.full_like(x, -1.0 / n_batch)
    for k in range(len(ws) - 1, 0, -1):
        dz = torch.ops.aten.threshold_backward(dz @ ws[k].t(), c_in[k], 0.0)
    d_action = dz @ ws[0][n_obs:].t()
    dz = d_action * (1.0 - action * action)
    grads = out if out is not None else [torch.empty_like(p) for p in actor.parameters()]
    for k in range(len(lin) - 1, -1, -1):
        h = a_in[k]
        torch.mm(dz.t(), h, out=grads[2 * k])  # weight (out, in)
        torch.sum(dz, dim=0, out=grads[2 * k + 1])  # bias
        if k > 0:
            dz = torch.ops.aten.threshold_backward(dz @ lin[k].weight, h, 0.0)
    return tuple(grads), loss


class InferenceActor:
    """The actor's forward pass in numpy (ReLU MLP, tanh output): microseconds per tick."""

    def __init__(self, weights: list[np.ndarray], biases: list[np.ndarray]) -> None:
        self.weights = weights
        self.biases = biases

    @classmethod
    def from_actor(cls, actor: Actor) -> InferenceActor:
        """Copy the weights of a torch actor."""
        lin = [m for m in actor.net if isinstance(m, nn.Linear)]
        return cls(
            [m.weight.detach().numpy().T.astype(np.float64) for m in lin],
            [m.bias.detach().numpy().astype(np.float64) for m in lin],
        )

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Actions in [-1, 1] for observations ``(..., obs_dim)``."""
        x = np.asarray(obs, np.float64)
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            x = np.maximum(x @ w + b, 0.0)
        return np.tanh(x @ self.weights[-1] + self.biases[-1])


def to_action(a: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Map actions in [-1, 1] ``(..., 2N)`` to the bounds ``(..., N, 2)``."""
    a = np.asarray(a)
    u = a.reshape(a.shape[:-1] + (-1, 2))
    return low + (np.clip(u, -1.0, 1.0) + 1.0) * 0.5 * (high - low)


def from_action(u: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Map actions ``(..., N, 2)`` within the bounds to [-1, 1] ``(..., 2N)``."""
    u = np.asarray(u)
    a = 2.0 * (u - low) / (high - low) - 1.0
    return a.reshape(u.shape[:-2] + (-1,))
