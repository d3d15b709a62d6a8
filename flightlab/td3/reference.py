"""TD3 written plainly, as cleanrl writes it: networks, then an autograd update.

This is the algorithm to read, and the reference that the learner training uses
(:class:`flightlab.td3.fast.TD3`: the same arithmetic with hand-written gradients over flat
buffers, or compiled) is tested against. Both share the networks, the initialisation and
everything but the update's arithmetic.

Example::

    agent = ReferenceTD3(obs_dim, act_dim, TD3Config(), seed=0)
    metrics = agent.update(batch)        # {"losses/qf1_loss": ..., "losses/actor_loss": ...}
    actor = agent.inference_actor()      # numpy, for the control loop
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from flightlab.settings.learning import TD3Config
from flightlab.td3.buffer import Batch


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

    def preactivation(self, obs: torch.Tensor) -> torch.Tensor:
        """The action before the output tanh (what ``td3.actor_preact_penalty`` keeps small)."""
        return self.net[:-1](obs)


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


class ReferenceTD3:
    """The learner: networks, targets, ``torch.optim.Adam`` and an autograd :meth:`update`.

    ``cfg.compile`` is ignored here: compiling is the fast learner's.
    """

    def __init__(self, obs_dim: int, act_dim: int, cfg: TD3Config, seed: int = 0) -> None:
        torch.manual_seed(seed)
        self.cfg = cfg
        self.actor = Actor(obs_dim, act_dim, cfg.hidden)
        self.actor_target = copy.deepcopy(self.actor)
        self.critic = TwinCritic(obs_dim, act_dim, cfg.hidden)
        self.critic_target = copy.deepcopy(self.critic)
        for p in [*self.actor_target.parameters(), *self.critic_target.parameters()]:
            p.requires_grad_(False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)
        self.n_updates = 0

    @torch.no_grad()
    def target(self, batch: Batch) -> torch.Tensor:
        """y = r + gamma^k (1 - terminated) min_i Q'_i(s', pi'(s') + clip(N(0, sigma~), -c, c)),
        k = 1, or the steps of an n-step transition (``batch.steps``)."""
        cfg = self.cfg
        noise = (torch.randn_like(batch.action) * cfg.policy_noise).clamp(
            -cfg.noise_clip, cfg.noise_clip
        )
        next_action = (self.actor_target(batch.next_obs) + noise).clamp(-1.0, 1.0)
        q_next = self.critic_target(batch.next_obs, next_action).min(dim=0).values
        return batch.reward + batch.discount(cfg.gamma) * q_next

    def actor_loss(self, batch: Batch) -> torch.Tensor:
        """-mean_b Q_1(s, pi(s)), plus the optional terms of ``td3``:

        - ``intervention_bc`` / ``demo_bc`` (``batch.bc_weight`` filled): behaviour cloning,
          ``mean_b|Q_1| * mean_b weight_b * ||pi(s_b) - executed_b||^2`` with ``mean|Q_1|`` held
          constant (TD3+BC's normalisation, Fujimoto & Gu 2021, so the weights are free of the
          reward's scale). It pulls the actor toward what was executed where the safety chain
          rewrote the proposal (an action the chain always rewrites is never executed, so the
          critic's value of it is extrapolation) and toward the expert's demonstrations;
        - ``actor_preact_penalty`` = lambda > 0: ``lambda * mean(u^2)`` over the pre-tanh outputs
          ``u``, which keeps the tanh out of saturation.
        """
        pre = self.actor.preactivation(batch.obs)
        pi = torch.tanh(pre)
        q = self.critic.q1(batch.obs, pi)
        loss = -q.mean()
        if batch.bc_weight is not None:
            scale = q.abs().mean().detach()
            loss = loss + scale * (batch.bc_weight * ((pi - batch.executed) ** 2).sum(1)).mean()
        if self.cfg.actor_preact_penalty > 0:
            loss = loss + self.cfg.actor_preact_penalty * (pre * pre).mean()
        return loss

    def update(self, batch: Batch) -> dict[str, float]:
        """One critic update; every ``policy_delay``-th call also the actor and the targets.

        - critic: sum over both critics of mean_b (Q_i(s, a) - y)^2, with y from :meth:`target`;
        - actor: :meth:`actor_loss`, gradients to the actor's weights only.
        """
        metrics = self._critic_step(batch)
        self.n_updates += 1
        if self.n_updates % self.cfg.policy_delay == 0:
            actor_loss = self.actor_loss(batch)
            self.actor_opt.zero_grad()
            actor_loss.backward()
            self.actor_opt.step()
            self.soft_update()
            metrics["losses/actor_loss"] = actor_loss.item()
        return metrics

    def critic_update(self, batch: Batch) -> dict[str, float]:
        """A critic-only update (:meth:`update`'s critic step) and a soft update of the target
        critics; the actor, its target and ``n_updates`` are untouched (the policy-evaluation
        warm-up of ``training.pretrain_updates``)."""
        metrics = self._critic_step(batch)
        with torch.no_grad():
            for p, t in zip(self.critic.parameters(), self.critic_target.parameters()):
                t.lerp_(p, self.cfg.tau)
        return metrics

    def _critic_step(self, batch: Batch) -> dict[str, float]:
        y = self.target(batch)
        q = self.critic(batch.obs, batch.action)
        per_critic = ((q - y) ** 2).mean(dim=1)
        self.critic_opt.zero_grad()
        per_critic.sum().backward()
        self.critic_opt.step()
        return {
            "losses/qf1_loss": per_critic[0].item(),
            "losses/qf2_loss": per_critic[1].item(),
            "values/qf1": q[0].mean().item(),
        }

    @torch.no_grad()
    def soft_update(self) -> None:
        """theta' <- tau theta + (1 - tau) theta' for the actor and the critics."""
        for net, target in ((self.actor, self.actor_target), (self.critic, self.critic_target)):
            for p, t in zip(net.parameters(), target.parameters()):
                t.lerp_(p, self.cfg.tau)

    def pretrain_actor(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        steps: int,
        lr: float,
        generator: torch.Generator,
    ) -> float:
        """Behaviour cloning: ``steps`` Adam steps (rate ``lr``, a fresh optimiser) on
        mean_b ||pi(s_b) - a_b||^2 over mini-batches of ``cfg.batch_size`` drawn from ``obs`` and
        ``actions`` (in [-1, 1]); then the target actor is set equal to the actor. Returns the
        last mini-batch's loss. The TD3 optimisers and counters are untouched."""
        opt = torch.optim.Adam(self.actor.parameters(), lr=lr)
        loss = torch.zeros(())
        for _ in range(steps):
            idx = torch.randint(0, len(obs), (self.cfg.batch_size,), generator=generator)
            loss = ((self.actor(obs[idx]) - actions[idx]) ** 2).sum(dim=1).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        with torch.no_grad():
            for p, t in zip(self.actor.parameters(), self.actor_target.parameters()):
                t.copy_(p)
        return float(loss.detach())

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
