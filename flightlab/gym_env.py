"""A gymnasium environment over a simulated mission, with the safety chain inside the environment.

Optional extra (``pip install -e '.[gym]'``), so that users can bring other learners::

    from flightlab.gym_env import FlightlabEnv
    env = FlightlabEnv(load_mission("missions/collision.yaml"), chain="cbf+shield")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Observations follow ``flightlab/observation.py``; actions are the joint action in ``[-1, 1]^(2N)``
(mapped to the mission's bounds); the reward is the paper's (``flightlab/reward.py``); an episode
terminates when every agent is at its goal or one leaves B, and is truncated at ``max_steps``.
``info`` holds the executed action, the chain's reasons and the step's violations.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from drivers.sim import VecSim
from flightlab.mission import Mission
from flightlab.observation import obs_dim, observe
from flightlab.reward import all_at_goal, outside_workspace, reward
from flightlab.td3 import to_action
from safety.chain import build_chain, select_chain
from safety.constraints import SafeZone


class FlightlabEnv(gym.Env):
    """One simulated mission as a gymnasium environment; the chain filters every action."""

    metadata = {"render_modes": []}

    def __init__(self, mission: Mission, chain: str | None = None) -> None:
        self.mission = select_chain(mission, chain) if chain else mission
        n = obs_dim(self.mission)
        # Offsets are divided by half the workspace diagonal: inside B every entry lies in [-2, 2].
        self.observation_space = gym.spaces.Box(-4.0, 4.0, (n,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2 * mission.n_agents,), np.float32)
        self._chain = build_chain(self.mission)
        self._zone = SafeZone(self.mission)
        self._sim = VecSim(self.mission, 1)
        self._steps = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Back to the mission's starts."""
        super().reset(seed=seed)
        self._sim = VecSim(self.mission, 1, seed=seed or 0)
        state = self._sim.reset()
        self._chain.reset()
        self._steps = 0
        return observe(self.mission, state[0]), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Filter, step, reward."""
        m = self.mission
        state = self._sim.state[0]
        proposed = to_action(np.asarray(action, np.float64), m.actions.low, m.actions.high)
        result = self._chain.apply(state, proposed)
        nxt = self._sim.step(result.action[None])[0]
        self._steps += 1
        r = float(reward(m, nxt, self._steps))
        terminated = bool(all_at_goal(m, nxt) or outside_workspace(m, nxt))
        truncated = self._steps >= m.episodes.max_steps
        info = {
            "executed": result.action,
            "reasons": {s.name: s.reason for s in result.steps},
            "violations": {k: float(v) for k, v in self._zone.violations(nxt).items()},
        }
        return observe(m, nxt), r, terminated, truncated, info
