"""Policies: map an observation to one proposed ``(v_m_s, omega_rad_s)`` per agent.

The built-in ones are the go-to-goal controller (the expert's nominal control) and a uniformly
random policy (to exercise the safety chain). A policy proposes; the safety chain decides.

Example::

    policy = make_policy(mission)
    policy.reset(episode=0)
    action = policy.act(obs)          # (N, 2)
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from flightlab import dynamics
from flightlab.errors import ConfigError
from flightlab.mission import Mission
from flightlab.plant import Observation

POLICY_TYPES = ("goto", "random")


class Policy(Protocol):
    """What the loop needs of a policy."""

    def reset(self, episode: int) -> None:
        """Start of an episode."""
        ...

    def act(self, obs: Observation) -> np.ndarray:
        """The proposed action ``(N, 2)`` for ``obs``."""
        ...


def goto_action(
    state: np.ndarray,
    goals: np.ndarray,
    k_v: float,
    k_omega: float,
    low: np.ndarray,
    high: np.ndarray,
) -> np.ndarray:
    """Go-to-goal control for states ``(..., N, 3)`` and goals ``(N, 2)``, clipped to the bounds.

    Turn towards the goal at ``k_omega`` times the heading error; move forward at ``k_v`` times the
    distance, scaled by the cosine of the heading error (no forward motion while facing away).
    """
    d = goals - state[..., :2]
    dist = np.linalg.norm(d, axis=-1)
    err = dynamics.wrap_angle(np.arctan2(d[..., 1], d[..., 0]) - state[..., 2])
    v = k_v * dist * np.maximum(np.cos(err), 0.0)
    w = k_omega * err
    return np.clip(np.stack([v, w], axis=-1), low, high)


class GoToGoal:
    """The go-to-goal controller of :func:`goto_action`, for the mission's goals and bounds."""

    def __init__(
        self, mission: Mission, k_v: float | None = None, k_omega: float | None = None
    ) -> None:
        self.goals = mission.goals
        self.k_v = mission.policy.k_v if k_v is None else k_v
        self.k_omega = mission.policy.k_omega if k_omega is None else k_omega
        self.low, self.high = mission.actions.low, mission.actions.high

    def reset(self, episode: int) -> None:
        """Stateless."""

    def act(self, obs: Observation) -> np.ndarray:
        """Go-to-goal action for every agent."""
        return goto_action(obs.state, self.goals, self.k_v, self.k_omega, self.low, self.high)


class RandomPolicy:
    """Uniformly random actions within the bounds, seeded per episode (``seed + episode``)."""

    def __init__(self, mission: Mission, seed: int | None = None) -> None:
        self.seed = mission.seed if seed is None else seed
        self.low, self.high = mission.actions.low, mission.actions.high
        self.n = mission.n_agents
        self._rng = np.random.default_rng(self.seed)

    def reset(self, episode: int) -> None:
        """Reseed for this episode, so each episode is reproducible on its own."""
        self._rng = np.random.default_rng([self.seed, episode])

    def act(self, obs: Observation) -> np.ndarray:
        """Uniform random action ``(N, 2)``."""
        return self._rng.uniform(self.low, self.high, size=(self.n, 2))


def make_policy(mission: Mission, name: str | None = None) -> Policy:
    """The policy named ``name`` (or the mission's ``policy.type``)."""
    kind = name or mission.policy.type
    if kind == "goto":
        return GoToGoal(mission)
    if kind == "random":
        return RandomPolicy(mission)
    raise ConfigError("--policy", f"unknown policy {kind!r}; known: {', '.join(POLICY_TYPES)}")
