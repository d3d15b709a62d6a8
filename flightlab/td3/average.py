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
        average.update(agent.actor)
    average.module                    # an Actor with the averaged weights
"""

from __future__ import annotations

import copy

import torch


class WeightAverage:
    """``theta_bar <- theta_bar + (theta - theta_bar) / horizon`` after every update, starting
    from the source's weights: a time constant of ``horizon`` updates."""

    def __init__(self, source: torch.nn.Module, horizon: int) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be at least 1 update, got {horizon}")
        self.horizon = int(horizon)
        self.module = copy.deepcopy(source).requires_grad_(False)
        self._mine = list(self.module.parameters())

    @torch.no_grad()
    def update(self, source: torch.nn.Module) -> None:
        """One update's step toward ``source``'s current weights."""
        theirs = list(source.parameters())
        if len(theirs) != len(self._mine):
            raise ValueError(f"{len(theirs)} parameters to average into {len(self._mine)}")
        torch._foreach_lerp_(self._mine, theirs, 1.0 / self.horizon)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {k: v.clone() for k, v in self.module.state_dict().items()}

    def load_state_dict(self, d: dict[str, torch.Tensor]) -> None:
        self.module.load_state_dict(d)
