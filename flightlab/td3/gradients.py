"""TD3's two losses differentiated by hand, layer by layer (the fast learner's arithmetic).

At the network sizes flown here building autograd's graph costs more than the arithmetic, so
:class:`flightlab.td3.fast.TD3` forms the gradients directly: :func:`critic_grads` for
``sum_i mean_b (Q_i(s, a) - y)^2`` and :func:`actor_grads` for the actor's loss of
:meth:`flightlab.td3.reference.ReferenceTD3.actor_loss`. Both are tested equal to autograd's
(tests/test_td3.py). The underscored forms take the weights as tensors, so that the compiled
update can trace them from flat buffers; ``fused`` picks the summation order inductor fuses best.

Example::

    grads, per_critic, q = critic_grads(agent.critic, batch.obs, batch.action, y)
    grads, loss = actor_grads(agent.actor, agent.critic, batch.obs)
"""

from __future__ import annotations

import torch
from torch import nn

from flightlab.td3.reference import Actor, TwinCritic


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


def _actor_layers(actor: Actor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    lin = [m for m in actor.net if isinstance(m, nn.Linear)]
    return [m.weight for m in lin], [m.bias for m in lin]


def actor_forward(actor: Actor, obs: torch.Tensor) -> torch.Tensor:
    """The actor's forward pass without module dispatch (the same arithmetic as ``actor(obs)``)."""
    return actor_forward_from(*_actor_layers(actor), obs)


def actor_forward_from(
    ws: list[torch.Tensor], bs: list[torch.Tensor], obs: torch.Tensor, fused: bool = False
) -> torch.Tensor:
    """The actor with weights ``ws`` ``(out, in)`` and biases ``bs``."""
    x = obs
    for w, b in zip(ws[:-1], bs[:-1]):
        x = _affine(b, x, w.t(), fused).relu_()
    return _affine(bs[-1], x, ws[-1].t(), fused).tanh_()


def critic_forward_from(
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
    return critic_grads_from(list(critic.weights), list(critic.biases), obs, action, y, out)


def critic_grads_from(
    ws: list[torch.Tensor],
    bs: list[torch.Tensor],
    obs: torch.Tensor,
    action: torch.Tensor,
    y: torch.Tensor,
    out: list[torch.Tensor] | None = None,
    fused: bool = False,
) -> tuple[tuple[torch.Tensor, ...], torch.Tensor, torch.Tensor]:
    """:func:`critic_grads` on the critics' stacked ``(2, in, out)`` weights and biases."""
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
    ``mean_b|Q_1| * mean_b weight_b * ||pi(s_b) - executed_b||^2`` (``mean|Q_1|`` held
    constant) and ``preact`` = lambda > 0 adds ``lambda * mean(u^2)`` over the pre-tanh outputs
    ``u``: the terms of :meth:`flightlab.td3.reference.ReferenceTD3.actor_loss`, which says why.
    """
    aws, abs_ = _actor_layers(actor)
    cws = [w[0] for w in critic.weights]
    cbs = [b[0] for b in critic.biases]
    return actor_grads_from(aws, abs_, cws, cbs, obs, out, bc, preact=preact)


def actor_grads_from(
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
