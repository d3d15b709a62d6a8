"""A mission's task, defined once: observation, reward, termination, truncation and starts.

In the spirit of dm_control's ``Task``: the physics (a plant, a vectorised simulator, a recorded
flight) produces states, and the task says what they mean. The control loop, the trainer's
batched rollout, the gymnasium environment and training from recorded flights all read their
MDP from here, so one mission is one MDP everywhere:

* observation: :func:`flightlab.observation.observe` of the joint state (and of the step, when
  the reward charges for time);
* reward: the paper's (:func:`flightlab.reward.reward`), for arriving in a state after ``t``
  steps, plus the potential-based shaping of ``reward.shaping_k`` when it is on;
* termination: every agent within ``delta`` of its goal (``goal``), or an agent outside the
  workspace B when ``episodes.terminate_outside`` (``outside``);
* truncation: the step budget ``episodes.max_steps`` spent (``truncated``), unless terminated;
* starts: the mission's starts, perturbed by seeded noise inside the safe set of the filter
  that will fly them (:func:`flightlab.starts.sample_start`).

Everything is vectorised over leading batch dimensions.

Example::

    task = Task(mission)
    obs = task.observe(state, t_step)               # (..., obs_dim)
    out = task.outcome(next_state, t_step + 1, state)   # reward, terminated, truncated, reason
    start = task.start(rng, 0.1, 0.3, task.start_barriers())
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from flightlab.mission import Mission
from flightlab.observation import obs_dim, observe
from flightlab.reward import all_at_goal, goal_distances, outside_workspace, reward
from flightlab.starts import sample_start, start_barriers
from safety.barriers import Barrier

#: Why a step ended its episode (``Outcome.reason``); ``RUNNING``: it did not.
RUNNING, GOAL, OUTSIDE, TRUNCATED = "", "goal", "outside", "truncated"


class Outcome(NamedTuple):
    """What arriving in a state after ``t`` steps means, with the state's leading shape."""

    #: The paper's reward for the step.
    reward: np.ndarray
    #: The episode ended in a terminal state (goal reached, or B left).
    terminated: np.ndarray
    #: The step budget ran out first (never together with ``terminated``).
    truncated: np.ndarray
    #: ``RUNNING``, ``GOAL``, ``OUTSIDE`` or ``TRUNCATED`` per episode (object array).
    reason: np.ndarray

    @property
    def done(self) -> np.ndarray:
        """Terminated or truncated."""
        return self.terminated | self.truncated


class Task:
    """The MDP of one mission (see the module docstring)."""

    def __init__(self, mission: Mission) -> None:
        self.mission = mission
        self.n_agents = mission.n_agents
        self.obs_dim = obs_dim(mission)
        self.max_steps = mission.episodes.max_steps
        self.terminate_outside = mission.episodes.terminate_outside

    def observe(self, state: np.ndarray, t_step: np.ndarray | int) -> np.ndarray:
        """The policy's observation of states ``(..., N, 3)`` after ``t_step`` steps:
        ``(..., obs_dim)`` float32 (the step is in it when the reward charges for time)."""
        return observe(self.mission, state, t_step)

    def goal_distances(self, state: np.ndarray) -> np.ndarray:
        """Each agent's distance to its goal, ``(..., N)``, m."""
        return goal_distances(self.mission, state)

    def outcome(
        self, state: np.ndarray, t_step: np.ndarray | int, prev: np.ndarray | None = None
    ) -> Outcome:
        """Reward, termination and truncation for arriving in ``state`` ``(..., N, 3)`` from
        ``prev`` after ``t_step`` steps of the episode (``prev`` is needed only with
        ``reward.shaping_k``, the shaping term's ``Phi(s)``)."""
        r = reward(self.mission, state, t_step)
        k = self.mission.reward.shaping_k
        if k > 0.0:
            if prev is None:
                raise ValueError("reward.shaping_k needs the state the step left (prev)")
            gamma = self.mission.td3.gamma
            phi = -k * goal_distances(self.mission, state).sum(axis=-1)
            phi_prev = -k * goal_distances(self.mission, prev).sum(axis=-1)
            r = r + gamma * phi - phi_prev
        goal = all_at_goal(self.mission, state)
        out = outside_workspace(self.mission, state) if self.terminate_outside else False
        terminated = goal | out
        truncated = ~terminated & (np.asarray(t_step) >= self.max_steps)
        reason = np.where(
            goal, GOAL, np.where(out, OUTSIDE, np.where(truncated, TRUNCATED, RUNNING))
        ).astype(object)
        return Outcome(np.asarray(r, float), np.asarray(terminated), np.asarray(truncated), reason)

    def start_barriers(self, extra: Sequence[Barrier] = ()) -> list[Barrier]:
        """The barriers a perturbed start must satisfy (:func:`flightlab.starts.start_barriers`)."""
        return start_barriers(self.mission, extra)

    def start(
        self,
        rng: np.random.Generator,
        noise_m: float,
        heading_rad: float,
        barriers: Sequence[Barrier],
    ) -> np.ndarray:
        """One start ``(N, 3)``: the mission's, perturbed by position noise of std ``noise_m``
        (m) and heading noise of half-width ``heading_rad`` (rad) inside ``barriers``."""
        return sample_start(self.mission, rng, noise_m, heading_rad, barriers)
