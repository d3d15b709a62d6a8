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

POLICY_TYPES = ("goto", "expert", "random", "hazard")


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


def heading_control(
    state: np.ndarray, desired: np.ndarray, k_omega: float, low: np.ndarray, high: np.ndarray
) -> np.ndarray:
    """Track desired planar velocities ``(..., N, 2)`` (m/s) with unicycle actions, clipped.

    Turn towards the desired direction at ``k_omega`` times the heading error; move at the
    desired speed scaled by the cosine of the error (no forward motion while facing away).
    """
    err = dynamics.wrap_angle(np.arctan2(desired[..., 1], desired[..., 0]) - state[..., 2])
    v = np.linalg.norm(desired, axis=-1) * np.maximum(np.cos(err), 0.0)
    return np.clip(np.stack([v, k_omega * err], axis=-1), low, high)


class Expert:
    """Go-to-goal that circles clockwise around agents and obstacles within reach.

    The desired velocity is the go-to-goal velocity plus, for every hazard closer than its
    keep-out radius + ``avoid_range_m`` and ahead of the agent (towards its goal), a tangential term (clockwise around the hazard, so that
    agents pass each other on a consistent side and deadlocks in front of obstacles break) whose
    weight grows linearly to ``avoid_gain * v_max`` at the keep-out radius, times the cosine of
    the hazard's bearing from the goal direction. Safety is not this
    controller's job: it is the nominal control that the CBF-QP filter corrects.
    """

    def __init__(self, mission: Mission, speed_spread: float = 0.0, seed: int = 0) -> None:
        """``speed_spread`` in [0, 1): each episode, every agent's top speed is scaled by a factor
        drawn uniformly from ``[1 - speed_spread, 1]`` (seeded by ``seed`` and the episode), so that
        demonstrations cover more relative positions than agents moving in lockstep would."""
        if not 0.0 <= speed_spread < 1.0:
            raise ValueError(f"speed_spread must be in [0, 1), got {speed_spread}")
        p = mission.policy
        self.spread, self.seed = float(speed_spread), int(seed)
        self.scale = np.ones(mission.n_agents)
        self.goals = mission.goals
        self.k_v, self.k_omega = p.k_v, p.k_omega
        self.gain, self.range_m = p.avoid_gain, p.avoid_range_m
        self.low, self.high = mission.actions.low, mission.actions.high
        self.v_max = float(mission.actions.v[1])
        zone = mission.zone
        self.agent_keep = zone.min_separation_m or 0.0
        clear = zone.clearance_m or 0.0
        self.centres = np.array([o.centre for o in mission.obstacles], float).reshape(-1, 2)
        self.obstacle_keep = np.array([o.radius_m + clear for o in mission.obstacles], float)

    def reset(self, episode: int) -> None:
        """Draw this episode's speed factors (all 1 without a spread)."""
        if self.spread:
            rng = np.random.default_rng([self.seed, episode])
            self.scale = 1.0 - self.spread * rng.uniform(0.0, 1.0, len(self.goals))

    def desired_velocity(self, state: np.ndarray) -> np.ndarray:
        """The planar velocity ``(N, 2)`` the expert wants, m/s."""
        pos = state[:, :2]
        to_goal = self.goals - pos
        dist = np.linalg.norm(to_goal, axis=-1, keepdims=True)
        speed = np.minimum(self.k_v * dist, self.v_max * self.scale[:, None])
        desired = to_goal / np.maximum(dist, 1e-9) * speed
        n = len(pos)
        hazards = [(np.delete(pos, i, axis=0), np.full(n - 1, self.agent_keep)) for i in range(n)]
        for i in range(n):
            others, keep = hazards[i]
            centres = np.concatenate([others, self.centres])
            keeps = np.concatenate([keep, self.obstacle_keep])
            r = pos[i] - centres
            d = np.linalg.norm(r, axis=-1)
            w = np.clip((keeps + self.range_m - d) / self.range_m, 0.0, 1.0)
            # Only hazards ahead (towards the goal) need circling; behind, they are being left.
            goal_dir = to_goal[i] / max(float(dist[i, 0]), 1e-9)
            w = w * np.maximum(-(r @ goal_dir) / np.maximum(d, 1e-9), 0.0)
            tangent = np.stack([r[:, 1], -r[:, 0]], axis=-1) / np.maximum(d, 1e-9)[:, None]
            desired[i] += self.gain * self.v_max * (w[:, None] * tangent).sum(axis=0)
        return desired

    def act(self, obs: Observation) -> np.ndarray:
        """The expert's nominal action ``(N, 2)``."""
        desired = self.desired_velocity(obs.state)
        return heading_control(obs.state, desired, self.k_omega, self.low, self.high)


class Hazard:
    """Full speed at a hazard (another agent or an obstacle centre): attacks the chain.

    Every ``hold_steps`` ticks each agent draws its next target, its nearest hazard with
    probability ``p_nearest`` and any hazard otherwise, and an aim offset uniform in
    ``[-max_offset_rad, max_offset_rad]``; the draws are seeded by the mission's seed (or
    ``seed``) and the episode, so every seed flies another attack and each is reproducible.
    """

    def __init__(
        self,
        mission: Mission,
        seed: int | None = None,
        hold_steps: int = 20,
        p_nearest: float = 0.7,
        max_offset_rad: float = 0.4,
    ) -> None:
        self.seed = mission.seed if seed is None else int(seed)
        self.hold_steps, self.p_nearest, self.max_offset = hold_steps, p_nearest, max_offset_rad
        self.k_omega = mission.policy.k_omega
        self.low, self.high = mission.actions.low, mission.actions.high
        self.v_max = float(mission.actions.v[1])
        self.centres = np.array([o.centre for o in mission.obstacles], float).reshape(-1, 2)
        self.n = mission.n_agents
        self.reset(0)

    def reset(self, episode: int) -> None:
        """Reseed for this episode."""
        self._rng = np.random.default_rng([self.seed, episode, 7])
        self._step = 0
        self._target = np.full(self.n, -1)  # -1: the nearest hazard
        self._offset = np.zeros(self.n)

    def act(self, obs: Observation) -> np.ndarray:
        """Aim every agent at its current target, offset by its current aim angle."""
        pos = obs.state[:, :2]
        n_targets = self.n - 1 + len(self.centres)
        if self._step % self.hold_steps == 0 and n_targets:
            nearest = self._rng.uniform(size=self.n) < self.p_nearest
            pick = self._rng.integers(0, n_targets, size=self.n)
            self._target = np.where(nearest, -1, pick)
            self._offset = self._rng.uniform(-self.max_offset, self.max_offset, size=self.n)
        self._step += 1
        desired = np.zeros_like(pos)
        for i in range(len(pos)):
            targets = np.concatenate([np.delete(pos, i, axis=0), self.centres])
            if not len(targets):
                continue
            r = targets - pos[i]
            d = np.linalg.norm(r, axis=-1)
            k = int(np.argmin(d)) if self._target[i] < 0 else int(self._target[i])
            c, s = np.cos(self._offset[i]), np.sin(self._offset[i])
            aim = np.array([c * r[k, 0] - s * r[k, 1], s * r[k, 0] + c * r[k, 1]])
            desired[i] = aim / max(d[k], 1e-9) * self.v_max
        return heading_control(obs.state, desired, self.k_omega, self.low, self.high)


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
    if kind == "expert":
        return Expert(mission)
    if kind == "random":
        return RandomPolicy(mission)
    if kind == "hazard":
        return Hazard(mission)
    if kind.endswith(".pt"):
        from flightlab.learned_policy import LearnedPolicy  # torch: only for a checkpoint

        return LearnedPolicy.from_checkpoint(mission, kind)
    raise ConfigError(
        "--policy",
        f"unknown policy {kind!r}; known: {', '.join(POLICY_TYPES)}, or a training checkpoint.pt",
    )
