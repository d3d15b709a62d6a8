"""A slow exponential average of a network's weights (``training.deliver: average``).

TD3's target actor averages the actor's weights over about ``1 / (tau policy_delay)`` gradient
updates (400 at the defaults), a small part of one flight batch (about 6,000 updates at 20
episodes of 300 steps). A deterministic actor evaluated after each batch then reflects its
latest few hundred updates, and one unlucky burst of them shows as a batch whose evaluation
drops (an agent parked short of its goal). The average here spans about ``horizon`` updates,
so the actor a run delivers is the mean of the weights it passed through over that span
(weight averaging along the trajectory: Polyak & Juditsky 1992; for deep RL, Nikishin et al.
2018, "Improving stability in deep reinforcement learning with weight averaging").

Example::

    average = WeightAverage(agent.actor, horizon=6000)
    for _ in range(n):
        agent.update(buffer.sample(256, rng))
        average.update()
    average.module                    # an Actor with the averaged weights
"""

from __future__ import annotations

import copy

import torch

from flightlab.td3.fast import flatten_parameters


class WeightAverage:
    """``theta_bar <- theta_bar + (theta - theta_bar) / horizon`` after every update, starting
    from the source's weights: a time constant of ``horizon`` updates.

    The average follows the module it was made from. Its own weights lie in one buffer; where
    the source's do too (:class:`~flightlab.td3.TD3`'s, see
    :func:`~flightlab.td3.fast.flatten_parameters`), a step is one operation on the two buffers.
    """

    def __init__(self, source: torch.nn.Module, horizon: int) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be at least 1 update, got {horizon}")
        self.horizon = int(horizon)
        self.module = copy.deepcopy(source).requires_grad_(False)
        self._flat = flatten_parameters(self.module)
        self._theirs = list(source.parameters())
        self._mine = list(self.module.parameters())
        self._theirs_flat = _one_buffer(self._theirs)

    @torch.no_grad()
    def update(self) -> None:
        """One update's step toward the source's current weights."""
        if self._theirs_flat is not None:
            self._flat.lerp_(self._theirs_flat, 1.0 / self.horizon)
        else:
            torch._foreach_lerp_(self._mine, self._theirs, 1.0 / self.horizon)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {k: v.clone() for k, v in self.module.state_dict().items()}

    def load_state_dict(self, d: dict[str, torch.Tensor]) -> None:
        self.module.load_state_dict(d)


def _one_buffer(params: list[torch.Tensor]) -> torch.Tensor | None:
    """A 1-D view of ``params`` where they lie back to back in one storage, in order; else
    None."""
    if not params:
        return None
    storage = params[0].untyped_storage()
    start = offset = params[0].storage_offset()
    for p in params:
        same = p.untyped_storage().data_ptr() == storage.data_ptr()
        if not (same and p.storage_offset() == offset and p.is_contiguous()):
            return None
        offset += p.numel()
    with torch.no_grad():
        return params[0].new_empty(0).set_(storage, start, (offset - start,))
