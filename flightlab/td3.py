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

from flightlab.errors import ConfigError
from flightlab.settings.learning import TD3Config


class Batch(NamedTuple):
    """A mini-batch of transitions (torch tensors, float32)."""

    obs: torch.Tensor
    action: torch.Tensor  # executed, in [-1, 1]
    reward: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor  # 1.0 where s' is terminal (no bootstrap); truncation is not
    #: The executed action, and each transition's weight in the actor's behaviour-cloning term
    #: (``td3.intervention_bc`` where the chain changed the policy's proposal, plus
    #: ``td3.demo_bc`` on the expert's demonstrations); filled only when that term is on.
    executed: torch.Tensor | None = None
    bc_weight: torch.Tensor | None = None


class ReplayBuffer:
    """A ring buffer of transitions, numpy-backed.

    All fields of a transition sit in one row of one array (``obs``, ``action`` ... are column
    views of it), so a mini-batch is one gather of rows: sampling 256 of 100,000 transitions took
    about 60 us as six gathers from six arrays, and about 15 us as one.
    """

    _FIELDS = ("obs", "next_obs", "action", "proposed", "reward", "terminated")

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        self.capacity = int(capacity)
        widths = (obs_dim, obs_dim, act_dim, act_dim, 1, 1)
        self._rows = np.zeros((capacity, sum(widths)), np.float32)
        self._cols: dict[str, slice] = {}
        start = 0
        for name, w in zip(self._FIELDS, widths):
            self._cols[name] = slice(start, start + w)
            start += w
        self.obs = self._rows[:, self._cols["obs"]]
        self.next_obs = self._rows[:, self._cols["next_obs"]]
        self.action = self._rows[:, self._cols["action"]]
        self.proposed = self._rows[:, self._cols["proposed"]]
        self.reward = self._rows[:, self._cols["reward"].start]
        self.terminated = self._rows[:, self._cols["terminated"].start]
        self.pos = 0
        self.full = False
        #: Rows ``[0, protected)`` are kept for good: the ring wraps around after them.
        self.protected = 0

    def protect(self) -> None:
        """Keep every row added so far for good (the expert's demonstrations, for
        ``td3.demo_bc``): once full, the ring overwrites only the rows after them."""
        if self.full or len(self) >= self.capacity:
            raise ValueError(
                f"{len(self)} rows to keep leave no room in a buffer of {self.capacity}"
            )
        self.protected = len(self)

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
            self.pos += 1
            if self.pos == self.capacity:
                self.pos, self.full = self.protected, True

    def sample(
        self,
        n: int,
        rng: np.random.Generator,
        action: str = "executed",
        bc: tuple[float, float] | None = None,
    ) -> Batch:
        """A uniform mini-batch; ``action``: which stored action fills ``Batch.action``
        (``executed`` or ``proposed``); ``bc = (beta_intervention, beta_demo)``: also fill
        ``Batch.executed`` and ``Batch.bc_weight``, ``beta_intervention`` where executed and
        proposed differ by more than 1e-6 plus ``beta_demo`` on the protected rows."""
        idx = rng.integers(0, len(self), n)
        rows = torch.from_numpy(np.take(self._rows, idx, axis=0))
        c = self._cols
        executed = rows[:, c["action"]]
        proposed = rows[:, c["proposed"]]
        extra: tuple = ()
        if bc is not None:
            changed = ((executed - proposed).abs().amax(dim=1) > 1e-6).float()
            demo = torch.from_numpy(idx < self.protected).float()
            extra = (executed, bc[0] * changed + bc[1] * demo)
        return Batch(
            rows[:, c["obs"]],
            executed if action == "executed" else proposed,
            rows[:, c["reward"].start],
            rows[:, c["next_obs"]],
            rows[:, c["terminated"].start],
            *extra,
        )

    def state_dict(self) -> dict:
        """Arrays (as tensors, loadable with ``weights_only=True``) and position."""
        n = len(self)
        out: dict = {k: torch.from_numpy(getattr(self, k)[:n].copy()) for k in self._FIELDS}
        return out | {"pos": self.pos, "full": self.full, "protected": self.protected}

    def load_state_dict(self, d: dict) -> None:
        """Restore from :meth:`state_dict`."""
        n = len(d["obs"])
        if n > self.capacity or tuple(d["obs"].shape[1:]) != self.obs.shape[1:]:
            raise ValueError(
                f"a buffer of {n} x {tuple(d['obs'].shape[1:])} does not fit "
                f"{self.capacity} x {self.obs.shape[1:]}"
            )
        for key in self._FIELDS:
            v = d[key]
            getattr(self, key)[:n] = v.numpy() if isinstance(v, torch.Tensor) else v
        self.pos, self.full = int(d["pos"]), bool(d["full"])
        self.protected = int(d.get("protected", 0))
        if self.full and n < self.capacity:  # a larger buffer than the saved one: not full yet
            self.pos, self.full = n, False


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

    def next_step_sizes(self) -> torch.Tensor:
        """Count a step and return ``(lr / bc1, 1 / sqrt(bc2))`` for :meth:`functional_step`."""
        self.t += 1
        bc1 = 1.0 - self.b1**self.t
        bc2 = 1.0 - self.b2**self.t
        return torch.tensor((self.lr / bc1, 1.0 / math.sqrt(bc2)))

    def functional_step(self, grad: torch.Tensor, step_sizes: torch.Tensor) -> None:
        """:meth:`step` with the bias corrections passed as a tensor (traceable by
        torch.compile without a recompile per step); ``step_sizes`` from
        :meth:`next_step_sizes`."""
        self.m.lerp_(grad, 1.0 - self.b1)
        self.v.mul_(self.b2).addcmul_(grad, grad, value=1.0 - self.b2)
        denom = self.v.sqrt() * step_sizes[1] + self.eps
        self.params.sub_(self.m / denom * step_sizes[0])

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
        self._actor_shapes = [p.shape for p in self.actor.parameters()]
        self._critic_shapes = [p.shape for p in self.critic.parameters()]
        self._step = None
        if cfg.compile:
            # The same arithmetic as the eager update (tested close), traced from the flat
            # buffers so that inductor fuses the ~100 small operations into a few kernels; one
            # graph per kind of update (critic only, critic and actor).
            self._step = torch.compile(self._traced_update, fullgraph=True, dynamic=False)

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
        - actor: -mean_b Q_1(s, pi(s)), gradients to the actor's weights only; with
          ``td3.intervention_bc`` or ``td3.demo_bc`` > 0 (``batch.bc_weight`` filled) plus
          the behaviour-cloning term of :func:`actor_grads`.
        """
        cfg = self.cfg
        if self._step is not None:
            try:
                return self._compiled_update(batch)
            except Exception as e:  # torch._dynamo is imported once compile is on
                if not isinstance(e, torch._dynamo.exc.TorchDynamoException):
                    raise
                first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                raise ConfigError(
                    "td3.compile",
                    f"torch.compile failed ({first[:200]}); it needs a working C++ compiler "
                    "(g++ on PATH, or CXX); set td3.compile: false to train without it",
                ) from None
        with torch.no_grad():
            metrics = self._critic_step(batch)
            self.n_updates += 1
            if self.n_updates % cfg.policy_delay == 0:
                bc = None
                if batch.bc_weight is not None:
                    bc = (batch.executed, batch.bc_weight)
                _, actor_loss = actor_grads(
                    self.actor,
                    self.critic,
                    batch.obs,
                    out=self._actor_grad_views,
                    bc=bc,
                    preact=cfg.actor_preact_penalty,
                )
                self.actor_opt.step(self._actor_grad)
                self.soft_update()
                metrics["losses/actor_loss"] = float(actor_loss)
        return metrics

    @torch.no_grad()
    def _compiled_update(self, batch: Batch) -> dict[str, float]:
        """:meth:`update` through the compiled step (``td3.compile``)."""
        cfg = self.cfg
        self.n_updates += 1
        with_actor = self.n_updates % cfg.policy_delay == 0
        critic_sizes = self.critic_opt.next_step_sizes()
        bc = with_actor and batch.bc_weight is not None
        per_critic, q1, actor_loss = self._step(
            batch.obs,
            batch.action,
            batch.reward,
            batch.next_obs,
            batch.terminated,
            torch.randn_like(batch.action),
            critic_sizes,
            self.actor_opt.next_step_sizes() if with_actor else critic_sizes,
            batch.executed if bc else None,
            batch.bc_weight if bc else None,
            with_actor,
        )
        metrics = {
            "losses/qf1_loss": float(per_critic[0]),
            "losses/qf2_loss": float(per_critic[1]),
            "values/qf1": float(q1),
        }
        if with_actor:
            metrics["losses/actor_loss"] = float(actor_loss)
        return metrics

    def _traced_update(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_obs: torch.Tensor,
        terminated: torch.Tensor,
        noise: torch.Tensor,
        critic_sizes: torch.Tensor,
        actor_sizes: torch.Tensor,
        executed: torch.Tensor | None,
        bc_weight: torch.Tensor | None,
        with_actor: bool,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """One update on the flat buffers, in the eager update's order (what torch.compile
        traces): target, critic gradients, the critics' Adam step; with ``with_actor`` then the
        actor's gradients (through the updated critic), its Adam step and the soft updates."""
        cfg = self.cfg
        at = _split(self._actor_target_flat, self._actor_shapes)
        noise = (noise * cfg.policy_noise).clamp(-cfg.noise_clip, cfg.noise_clip)
        next_action = _actor_forward(at[0::2], at[1::2], next_obs, fused=True) + noise
        ct = _split(self._critic_target_flat, self._critic_shapes)
        n = len(ct) // 2
        q_next = _critic_forward(ct[:n], ct[n:], next_obs, next_action.clamp(-1.0, 1.0), True)
        y = reward + cfg.gamma * (1.0 - terminated) * q_next.min(dim=0).values
        c = _split(self._critic_flat, self._critic_shapes)
        grads, per_critic, q = _critic_grads(c[:n], c[n:], obs, action, y, fused=True)
        self.critic_opt.functional_step(torch.cat([g.reshape(-1) for g in grads]), critic_sizes)
        if not with_actor:
            return per_critic, q[0].mean(), None
        a = _split(self._actor_flat, self._actor_shapes)
        bc = None if bc_weight is None else (executed, bc_weight)
        grads, actor_loss = _actor_grads(
            a[0::2],
            a[1::2],
            [w[0] for w in c[:n]],
            [b[0] for b in c[n:]],
            obs,
            bc=bc,
            fused=True,
            preact=cfg.actor_preact_penalty,
        )
        self.actor_opt.functional_step(torch.cat([g.reshape(-1) for g in grads]), actor_sizes)
        self._actor_target_flat.lerp_(self._actor_flat, cfg.tau)
        self._critic_target_flat.lerp_(self._critic_flat, cfg.tau)
        return per_critic, q[0].mean(), actor_loss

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
            self._actor_target_flat.copy_(self._actor_flat)
        return float(loss.detach())

    @torch.no_grad()
    def critic_update(self, batch: Batch) -> dict[str, float]:
        """A critic-only update (the eager arithmetic of :meth:`update`'s critic step) and a soft
        update of the target critics; the actor, its target and ``n_updates`` are untouched
        (the policy-evaluation warm-up of ``training.pretrain_updates``)."""
        metrics = self._critic_step(batch)
        self._critic_target_flat.lerp_(self._critic_flat, self.cfg.tau)
        return metrics

    @torch.no_grad()
    def _critic_step(self, batch: Batch) -> dict[str, float]:
        """The critics' eager step: target, hand-written gradients, Adam; returns its metrics."""
        y = self.target(batch)
        _, per_critic, q = critic_grads(
            self.critic, batch.obs, batch.action, y, out=self._critic_grad_views
        )
        self.critic_opt.step(self._critic_grad)
        return {
            "losses/qf1_loss": float(per_critic[0]),
            "losses/qf2_loss": float(per_critic[1]),
            "values/qf1": float(q[0].mean()),
        }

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


def _split(flat: torch.Tensor, shapes: list[torch.Size]) -> list[torch.Tensor]:
    """Views of ``flat`` with ``shapes``, in order."""
    out, offset = [], 0
    for shape in shapes:
        n = math.prod(shape)
        out.append(flat[offset : offset + n].view(shape))
        offset += n
    return out


def _affine(b: torch.Tensor, x: torch.Tensor, w: torch.Tensor, fused: bool) -> torch.Tensor:
    """``x @ w + b`` (``w``: ``(in, out)``, or stacked ``(2, in, out)`` with ``x`` ``(2, B, in)``).

    ``fused`` (the compiled update): a matmul and an add that inductor merges into the next
    pointwise kernel, and a one-output layer as a multiply and a sum, which fuse too, instead of
    a GEMM call and a copy of the broadcast bias. The same values, in another order of summation.
    """
    if not fused:
        return torch.baddbmm(b, x, w) if x.dim() == 3 else torch.addmm(b, x, w)
    if w.shape[-1] == 1:
        return (x * w[..., 0].unsqueeze(-2)).sum(-1, keepdim=True) + b
    return torch.matmul(x, w) + b


def _linears(actor: Actor) -> list[nn.Linear]:
    return [m for m in actor.net if isinstance(m, nn.Linear)]


def _actor_layers(actor: Actor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    lin = _linears(actor)
    return [m.weight for m in lin], [m.bias for m in lin]


def actor_forward(actor: Actor, obs: torch.Tensor) -> torch.Tensor:
    """The actor's forward pass without module dispatch (the same arithmetic as ``actor(obs)``)."""
    return _actor_forward(*_actor_layers(actor), obs)


def _actor_forward(
    ws: list[torch.Tensor], bs: list[torch.Tensor], obs: torch.Tensor, fused: bool = False
) -> torch.Tensor:
    """The actor with weights ``ws`` ``(out, in)`` and biases ``bs``."""
    x = obs
    for w, b in zip(ws[:-1], bs[:-1]):
        x = _affine(b, x, w.t(), fused).relu_()
    return _affine(bs[-1], x, ws[-1].t(), fused).tanh_()


def _critic_forward(
    ws: list[torch.Tensor],
    bs: list[torch.Tensor],
    obs: torch.Tensor,
    action: torch.Tensor,
    fused: bool = False,
) -> torch.Tensor:
    """Both critics, ``(2, B)``, with stacked weights ``ws`` ``(2, in, out)`` and biases ``bs``."""
    x = torch.cat([obs, action], dim=-1).unsqueeze(0).expand(2, -1, -1)
    for k, (w, b) in enumerate(zip(ws, bs)):
        x = _affine(b, x, w, fused)
        if k < len(ws) - 1:
            x = x.relu_()
    return x[..., 0]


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
    return _critic_grads(list(critic.weights), list(critic.biases), obs, action, y, out)


def _critic_grads(
    ws: list[torch.Tensor],
    bs: list[torch.Tensor],
    obs: torch.Tensor,
    action: torch.Tensor,
    y: torch.Tensor,
    out: list[torch.Tensor] | None = None,
    fused: bool = False,
) -> tuple[tuple[torch.Tensor, ...], torch.Tensor, torch.Tensor]:
    n_batch = obs.shape[0]
    x = torch.cat([obs, action], dim=-1).unsqueeze(0).expand(2, -1, -1)
    inputs = [x]
    n = len(ws)
    for k, (w, b) in enumerate(zip(ws, bs)):
        x = _affine(b, x, w, fused)
        if k < n - 1:
            x = x.relu_()
            inputs.append(x)
    q = x[..., 0]
    diff = q - y
    per_critic = (diff * diff).mean(dim=1)
    dz = (diff * (2.0 / n_batch)).unsqueeze(-1)
    dws: list[torch.Tensor] = [dz] * n
    dbs: list[torch.Tensor] = [dz] * n
    for k in range(n - 1, -1, -1):
        h = inputs[k]
        if out is None:  # functional (what torch.compile traces)
            dws[k] = torch.bmm(h.transpose(1, 2), dz)
            dbs[k] = torch.sum(dz, dim=1, keepdim=True)
        else:
            dws[k] = torch.bmm(h.transpose(1, 2), dz, out=out[k])
            dbs[k] = torch.sum(dz, dim=1, keepdim=True, out=out[n + k])
        if k > 0:
            # ReLU's backward: pass the gradient where the unit was on (h > 0).
            dz = torch.ops.aten.threshold_backward(torch.bmm(dz, ws[k].transpose(1, 2)), h, 0.0)
    return (*dws, *dbs), per_critic, q


@torch.no_grad()
def actor_grads(
    actor: Actor,
    critic: TwinCritic,
    obs: torch.Tensor,
    out: list[torch.Tensor] | None = None,
    bc: tuple[torch.Tensor, torch.Tensor] | None = None,
    preact: float = 0.0,
) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
    """Gradients of ``-mean_b Q_1(s, pi(s))`` to the actor's parameters, by hand.

    Returns ``(grads in actor.parameters() order, loss)``. The gradient flows back through Q_1 to
    its action input (the critic's own gradients are not formed), through the tanh
    (``1 - a^2``) and the actor's layers as in :func:`critic_grads`.

    ``bc = (executed, weight)`` adds the behaviour-cloning term
    ``mean_b|Q_1| * mean_b weight_b * ||pi(s_b) - executed_b||^2`` (``mean|Q_1|``
    held constant, as TD3+BC's normalisation, Fujimoto & Gu 2021). The update weighs with
    ``td3.intervention_bc`` the transitions where the safety chain rewrote the policy's proposal
    (the actor is pulled toward what was executed: an action the chain always rewrites is never
    executed, so the critic's value of it is extrapolation) and with ``td3.demo_bc`` the
    expert's demonstrations (TD3+BC on P_dem: the actor stays near the expert where the critic
    is still learning). Scaled by ``mean|Q|`` so the weights are free of the reward's scale.

    ``preact`` = lambda > 0 adds ``lambda * mean(u^2)`` over the actor's pre-tanh outputs ``u``
    (``td3.actor_preact_penalty``), which keeps the tanh out of saturation.
    """
    aws, abs_ = _actor_layers(actor)
    cws = [w[0] for w in critic.weights]
    cbs = [b[0] for b in critic.biases]
    return _actor_grads(aws, abs_, cws, cbs, obs, out, bc, preact=preact)


def _actor_grads(
    aws: list[torch.Tensor],
    abs_: list[torch.Tensor],
    cws: list[torch.Tensor],
    cbs: list[torch.Tensor],
    obs: torch.Tensor,
    out: list[torch.Tensor] | None = None,
    bc: tuple[torch.Tensor, torch.Tensor] | None = None,
    fused: bool = False,
    preact: float = 0.0,
) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
    """:func:`actor_grads` on the actor's ``(out, in)`` weights and critic 1's ``(in, out)``."""
    n_batch, n_obs = obs.shape
    a_in = [obs]
    x = obs
    for w, b in zip(aws[:-1], abs_[:-1]):
        x = _affine(b, x, w.t(), fused).relu_()
        a_in.append(x)
    pre = _affine(abs_[-1], x, aws[-1].t(), fused)
    action = torch.tanh(pre)
    x = torch.cat([obs, action], dim=-1)
    c_in = [x]
    for k, (w, b) in enumerate(zip(cws, cbs)):
        x = _affine(b, x, w, fused)
        if k < len(cws) - 1:
            x = x.relu_()
            c_in.append(x)
    loss = -x.mean()
    dz = torch.full_like(x, -1.0 / n_batch)
    for k in range(len(cws) - 1, 0, -1):
        dz = torch.ops.aten.threshold_backward(dz @ cws[k].t(), c_in[k], 0.0)
    d_action = dz @ cws[0][n_obs:].t()
    if bc is not None:
        executed, weight = bc
        scale = x.abs().mean()
        diff = action - executed
        loss = loss + scale * (weight * (diff * diff).sum(dim=1)).mean()
        d_action = d_action + diff * (weight * (2.0 / n_batch) * scale).unsqueeze(1)
    dz = d_action * (1.0 - action * action)
    if preact > 0:
        loss = loss + preact * (pre * pre).mean()
        dz = dz + pre * (2.0 * preact / pre.numel())
    n = len(aws)
    grads: list[torch.Tensor] = [dz] * (2 * n)
    for k in range(n - 1, -1, -1):
        h = a_in[k]
        if out is None:
            grads[2 * k] = torch.mm(dz.t(), h)  # weight (out, in)
            grads[2 * k + 1] = torch.sum(dz, dim=0)  # bias
        else:
            grads[2 * k] = torch.mm(dz.t(), h, out=out[2 * k])
            grads[2 * k + 1] = torch.sum(dz, dim=0, out=out[2 * k + 1])
        if k > 0:
            dz = torch.ops.aten.threshold_backward(dz @ aws[k], h, 0.0)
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


class ExplorationNoise:
    """TD3's Gaussian exploration noise of std ``sigma``, independent per step (``rho`` 0) or an
    AR(1) (Ornstein-Uhlenbeck) process ``n_t = rho n_(t-1) + sqrt(1 - rho^2) sigma eps_t`` that
    starts stationary, so every step's noise has std ``sigma`` and neighbouring steps correlate
    by ``rho`` (deviations last about ``1 / (1 - rho)`` steps). One per flight of ``shape``
    ``(n_envs, act_dim)``; with ``rho`` 0 it draws from ``rng`` as ``rng.normal(0, sigma)``
    per step."""

    def __init__(
        self, sigma: float, rho: float, shape: tuple[int, ...], rng: np.random.Generator
    ) -> None:
        self.sigma, self.rho, self.shape, self.rng = float(sigma), float(rho), shape, rng
        self._n = rng.normal(0.0, sigma, shape) if rho > 0 else None

    def sample(self) -> np.ndarray:
        """The next step's noise, ``shape``."""
        eps = self.rng.normal(0.0, self.sigma, self.shape)
        if self._n is None:
            return eps
        self._n = self.rho * self._n + math.sqrt(1.0 - self.rho**2) * eps
        return self._n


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
