"""The learner training uses: :class:`TD3`, the reference's algorithm made fast.

The same arithmetic as :class:`flightlab.td3.reference.ReferenceTD3` (tested equal to a
tolerance, tests/test_td3.py), in three steps that each removed what dominated an update at
these network sizes:

- the gradients are written out by hand (:mod:`flightlab.td3.gradients`) instead of building
  autograd's graph;
- each network's parameters live in one flat buffer, so Adam (:class:`FlatAdam`) and the soft
  target update are a few operations on it, and the gradients are written straight into flat
  buffers too;
- with ``td3.compile`` the whole update is traced from the flat buffers by ``torch.compile``,
  which fuses its ~100 small operations into a few kernels; once a kind of update is compiled,
  its graph is called directly, without dynamo's per-call frame evaluation and guards.

Example::

    agent = TD3(obs_dim, act_dim, TD3Config(), seed=0)
    metrics = agent.update(buffer.sample(256, rng))    # {"losses/qf1_loss": ..., ...}
    actor = agent.inference_actor()                    # numpy, cheap per tick
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn

from flightlab.errors import ConfigError
from flightlab.settings.learning import TD3Config
from flightlab.td3.buffer import Batch
from flightlab.td3.gradients import (
    actor_forward,
    actor_forward_from,
    actor_grads,
    actor_grads_from,
    critic_forward_from,
    critic_grads,
    critic_grads_from,
)
from flightlab.td3.reference import ReferenceTD3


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
        # What next_step_sizes returns, written through a numpy view: building a new tensor
        # from two floats costs about 8 us, a write 0.2 us.
        self._sizes = torch.zeros(2)  # the default dtype, as torch.tensor of floats gives
        self._sizes_np = self._sizes.numpy()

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
        """Count a step and return ``(lr / bc1, 1 / sqrt(bc2))`` for :meth:`functional_step`:
        the same tensor each time, overwritten by the next call."""
        self.t += 1
        bc1 = 1.0 - self.b1**self.t
        bc2 = 1.0 - self.b2**self.t
        self._sizes_np[0] = self.lr / bc1
        self._sizes_np[1] = 1.0 / math.sqrt(bc2)
        return self._sizes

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


class TD3(ReferenceTD3):
    """:class:`ReferenceTD3` with hand-written gradients over flat buffers, or compiled
    (``td3.compile``): the same networks, initialisation, checkpoints and :meth:`update`."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: TD3Config, seed: int = 0) -> None:
        super().__init__(obs_dim, act_dim, cfg, seed)
        self._actor_flat = flatten_parameters(self.actor)
        self._critic_flat = flatten_parameters(self.critic)
        self._actor_target_flat = flatten_parameters(self.actor_target)
        self._critic_target_flat = flatten_parameters(self.critic_target)
        self._actor_grad = torch.zeros_like(self._actor_flat)
        self._critic_grad = torch.zeros_like(self._critic_flat)
        self._actor_grad_views = views_like(self._actor_grad, list(self.actor.parameters()))
        self._critic_grad_views = views_like(self._critic_grad, list(self.critic.parameters()))
        # In place of the reference's torch.optim.Adam, over the flat buffers.
        self.actor_opt = FlatAdam(self._actor_flat, cfg.actor_lr)
        self.critic_opt = FlatAdam(self._critic_flat, cfg.critic_lr)
        self._actor_shapes = [p.shape for p in self.actor.parameters()]
        self._critic_shapes = [p.shape for p in self.critic.parameters()]
        self._step = None
        #: Each kind of update's compiled graph with the names of its inputs, by
        #: :func:`_kind` (filled by :meth:`_keep_graph`).
        self._graphs: dict[tuple, tuple[Callable, tuple[str, ...]]] = {}
        #: Whether :meth:`update` calls a kind's compiled graph directly once dynamo has
        #: compiled it (False: through dynamo every time, the same arithmetic;
        #: ``bench/bench_dispatch.py`` compares the two).
        self.direct_calls = True
        if cfg.compile:
            # The same arithmetic as the eager update (tested close), traced from the flat
            # buffers so that inductor fuses the ~100 small operations into a few kernels; one
            # graph per kind of update (critic only, critic and actor).
            self._step = torch.compile(
                self._traced_update, fullgraph=True, dynamic=False, backend=_inductor
            )

    def target(self, batch: Batch) -> torch.Tensor:
        """:meth:`ReferenceTD3.target`, the target actor without module dispatch."""
        cfg = self.cfg
        with torch.no_grad():
            noise = (torch.randn_like(batch.action) * cfg.policy_noise).clamp(
                -cfg.noise_clip, cfg.noise_clip
            )
            next_action = (actor_forward(self.actor_target, batch.next_obs) + noise).clamp(
                -1.0, 1.0
            )
            q_next = self.critic_target(batch.next_obs, next_action).min(dim=0).values
            return batch.reward + batch.discount(cfg.gamma) * q_next

    def update(self, batch: Batch) -> dict[str, float]:
        """:meth:`ReferenceTD3.update`, with the exact derivatives of its two losses written out
        layer by layer (:func:`~flightlab.td3.gradients.critic_grads`,
        :func:`~flightlab.td3.gradients.actor_grads`), or through the compiled step."""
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
        inputs = {
            "obs": batch.obs,
            "action": batch.action,
            "reward": batch.reward,
            "next_obs": batch.next_obs,
            "terminated": batch.terminated,
            "steps": batch.steps,
            "noise": torch.randn_like(batch.action),
            "critic_sizes": critic_sizes,
            "actor_sizes": self.actor_opt.next_step_sizes() if with_actor else critic_sizes,
            "executed": batch.executed if bc else None,
            "bc_weight": batch.bc_weight if bc else None,
        }
        kind = _kind(inputs, with_actor)
        graph = self._graphs.get(kind) if self.direct_calls else None
        if graph is not None:
            fn, names = graph
            named = inputs | self._state_tensors()
            figures = fn(*[named[n] for n in names])[0]
        else:
            _last_compiled.clear()
            figures = self._step(**inputs, with_actor=with_actor)
            self._keep_graph(kind, inputs)
        qf1_loss, qf2_loss, q1, actor_loss = figures.tolist()  # one conversion for all four
        metrics = {"losses/qf1_loss": qf1_loss, "losses/qf2_loss": qf2_loss, "values/qf1": q1}
        if with_actor:
            metrics["losses/actor_loss"] = actor_loss
        return metrics

    def _keep_graph(self, kind: tuple, inputs: dict[str, torch.Tensor | None]) -> None:
        """After a call through dynamo that compiled a graph: keep it for ``kind``, with the
        names of its inputs, so the next updates of that kind call it directly.

        Dynamo's frame evaluation, guards and wrappers took about 70 us of a 900 us update at
        (64, 64) on this core; :func:`_kind` keys the graphs on what those guards check of the
        tensors that change between calls (shapes, strides, dtypes, which are None, ...) and on
        the kind of update. A graph whose inputs are not all among ``inputs`` and the learner's
        buffers, or that returns more than the figures, stays behind dynamo, and so does a kind
        whose graph another learner of this process compiled (dynamo shares it)."""
        if not _last_compiled:
            return
        fn, ids, n_outputs = _last_compiled.pop()
        by_id = {id(v): k for k, v in (inputs | self._state_tensors()).items() if v is not None}
        names = [by_id.get(i) for i in ids]
        if n_outputs == 1 and None not in names:
            self._graphs[kind] = (fn, tuple(names))

    def _state_tensors(self) -> dict[str, torch.Tensor]:
        """The buffers :meth:`_traced_update` reads and writes, by the names of
        :meth:`_keep_graph`."""
        return {
            "_actor_flat": self._actor_flat,
            "_critic_flat": self._critic_flat,
            "_actor_target_flat": self._actor_target_flat,
            "_critic_target_flat": self._critic_target_flat,
            "actor_opt.m": self.actor_opt.m,
            "actor_opt.v": self.actor_opt.v,
            "critic_opt.m": self.critic_opt.m,
            "critic_opt.v": self.critic_opt.v,
        }

    def _traced_update(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_obs: torch.Tensor,
        terminated: torch.Tensor,
        steps: torch.Tensor | None,
        noise: torch.Tensor,
        critic_sizes: torch.Tensor,
        actor_sizes: torch.Tensor,
        executed: torch.Tensor | None,
        bc_weight: torch.Tensor | None,
        with_actor: bool,
    ) -> torch.Tensor:
        """One update on the flat buffers, in the eager update's order (what torch.compile
        traces): target, critic gradients, the critics' Adam step; with ``with_actor`` then the
        actor's gradients (through the updated critic), its Adam step and the soft updates.

        Returns ``(qf1 loss, qf2 loss, mean Q1, actor loss)`` as one tensor (the actor loss NaN
        without ``with_actor``)."""
        cfg = self.cfg
        discount = Batch.discount_of(terminated, steps, cfg.gamma)
        at = _split(self._actor_target_flat, self._actor_shapes)
        noise = (noise * cfg.policy_noise).clamp(-cfg.noise_clip, cfg.noise_clip)
        next_action = actor_forward_from(at[0::2], at[1::2], next_obs, fused=True) + noise
        ct = _split(self._critic_target_flat, self._critic_shapes)
        n = len(ct) // 2
        q_next = critic_forward_from(ct[:n], ct[n:], next_obs, next_action.clamp(-1.0, 1.0), True)
        y = reward + discount * q_next.min(dim=0).values
        c = _split(self._critic_flat, self._critic_shapes)
        grads, per_critic, q = critic_grads_from(c[:n], c[n:], obs, action, y, fused=True)
        self.critic_opt.functional_step(torch.cat([g.reshape(-1) for g in grads]), critic_sizes)
        if not with_actor:
            return torch.cat(
                [per_critic, q[0].mean().reshape(1), per_critic.new_full((1,), math.nan)]
            )
        a = _split(self._actor_flat, self._actor_shapes)
        bc = None if bc_weight is None else (executed, bc_weight)
        grads, actor_loss = actor_grads_from(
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
        return torch.cat([per_critic, q[0].mean().reshape(1), actor_loss.reshape(1)])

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


#: What :func:`_inductor` compiled last: ``(graph, ids of its example inputs, outputs)``.
_last_compiled: list[tuple[Callable, list[int], int]] = []

#: Whether inductor writes the code that calls a graph's kernels in C++ (its ``cpp_wrapper``)
#: instead of Python. The same kernels and library calls in the same order, so the same numbers
#: bit for bit (tests/test_td3.py); at (64, 64) the Python wrapper's ~100 statements per call
#: (allocations, views, size asserts) were a tenth to a sixth of an update on this machine
#: (``python bench/bench_dispatch.py --wrapper``). Read when a graph compiles.
CPP_WRAPPER = True


def _inductor(gm: torch.fx.GraphModule, example_inputs: list) -> Callable:
    """The inductor backend as ``torch.compile``'s default runs it (with :data:`CPP_WRAPPER`),
    keeping the graph it compiled and the identities of its inputs for
    :meth:`TD3._keep_graph` (one function for every learner, so that dynamo shares the graphs
    between them as it does for its own backend)."""
    from torch._inductor.compile_fx import compile_fx

    compiled = compile_fx(gm, example_inputs, config_patches={"cpp_wrapper": CPP_WRAPPER})
    outputs = gm.graph.output_node().args[0]
    _last_compiled[:] = [(compiled, [id(x) for x in example_inputs], len(outputs))]
    return compiled


def _kind(inputs: dict[str, torch.Tensor | None], with_actor: bool) -> tuple:
    """What selects a compiled graph of :meth:`TD3._traced_update`: whether the actor steps, and
    what dynamo's tensor guards check of each input (shape, strides, dtype, device, whether it
    requires grad), or that it is None."""
    return (with_actor,) + tuple(
        None if t is None else (t.shape, t.stride(), t.dtype, t.device, t.requires_grad)
        for t in inputs.values()
    )


def _split(flat: torch.Tensor, shapes: list[torch.Size]) -> list[torch.Tensor]:
    """Views of ``flat`` with ``shapes``, in order."""
    out, offset = [], 0
    for shape in shapes:
        n = math.prod(shape)
        out.append(flat[offset : offset + n].view(shape))
        offset += n
    return out
