"""A gymnasium environment over a simulated mission, with the safety chain inside the environment.

Optional extra (``pip install -e '.[gym]'``), so that users can bring other learners::

    from flightlab.gym_env import FlightlabEnv
    env = FlightlabEnv(load_mission("missions/collision.yaml"), chain="cbf+shield")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

``reset(seed=..., options={"start_noise_m": 0.1, "start_heading_rad": 0.3})`` starts from a
perturbed start (seeded through the environment's ``np_random``). Observations follow
``flightlab/observation.py``; actions are the joint action in ``[-1, 1]^(2N)``
(mapped to the mission's bounds); reward, termination (every agent at its goal, or one outside B
with ``episodes.terminate_outside``) and truncation (``max_steps``) are the mission's
:class:`~flightlab.task.Task`, the same as in the control loop and in training.
``info`` holds the executed action, the chain's reasons and the step's violations.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from drivers import create_vec_sim
from flightlab.mission import Mission
from flightlab.task import Task
from flightlab.td3 import to_action
from safety.chain import build_chain, select_chain
from safety.constraints import SafeZone


class FlightlabEnv(gym.Env):
    """One simulated mission as a gymnasium environment; the chain filters every action."""

    metadata = {"render_modes": []}

    def __init__(self, mission: Mission, chain: str | None = None) -> None:
        self.mission = select_chain(mission, chain) if chain else mission
        self.task = Task(self.mission)
        n = self.task.obs_dim
        # Offsets are divided by half the workspace diagonal: inside B every entry lies in [-2, 2].
        self.observation_space = gym.spaces.Box(-4.0, 4.0, (n,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2 * mission.n_agents,), np.float32)
        self._chain = build_chain(self.mission)
        self._zone = SafeZone(self.mission.zone)
        self._sim = create_vec_sim("sim", self.mission, 1)
        self._start_barriers = self.task.start_barriers()
        self._steps = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """A new episode from the mission's starts, or perturbed ones.

        ``seed`` reseeds the environment's ``np_random`` (gymnasium's rule: only when given);
        the simulator's noise and the start's perturbation are drawn from it, so every unseeded
        reset draws anew. ``options``: ``start_noise_m`` (Gaussian std of the start positions,
        m) and ``start_heading_rad`` (uniform half-width of the headings, rad) perturb the start
        inside the filter's safe set (:func:`flightlab.starts.sample_start`); ``start``, an
        ``(N, 3)`` array, gives it outright.
        """
        super().reset(seed=seed)
        opts = dict(options or {})
        unknown = set(opts) - {"start_noise_m", "start_heading_rad", "start"}
        if unknown:
            raise ValueError(
                f"unknown reset options {sorted(unknown)}; known: start_noise_m, "
                "start_heading_rad, start"
            )
        m = self.mission
        if "start" in opts:
            start = np.asarray(opts["start"], float)
            if start.shape != (m.n_agents, 3) or not np.all(np.isfinite(start)):
                raise ValueError(f"options['start'] must be a finite ({m.n_agents}, 3) array")
        else:
            noise = float(opts.get("start_noise_m", 0.0))
            heading = float(opts.get("start_heading_rad", 0.0))
            if not (noise >= 0.0 and heading >= 0.0):
                raise ValueError("start_noise_m and start_heading_rad must be 0 or more")
            start = self.task.start(self.np_random, noise, heading, self._start_barriers)
        self._sim = create_vec_sim("sim", m, 1, seed=int(self.np_random.integers(2**63)))
        state = self._sim.reset(start[None])
        self._chain.reset()
        self._steps = 0
        return self.task.observe(state[0], 0), {"start": self._sim.state[0].copy()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Filter, step, reward."""
        m = self.mission
        state = self._sim.state[0]
        prev = state.copy()
        proposed = to_action(np.asarray(action, np.float64), m.actions.low, m.actions.high)
        result = self._chain.apply(state, proposed)
        nxt = self._sim.step(result.action[None])[0]
        self._steps += 1
        out = self.task.outcome(nxt, self._steps, prev)
        info = {
            "executed": result.action,
            "reasons": {s.name: s.reason for s in result.steps},
            "violations": {k: float(v) for k, v in self._zone.violations(nxt).items()},
        }
        terminated, truncated = bool(out.terminated), bool(out.truncated)
        return self.task.observe(nxt, self._steps), float(out.reward), terminated, truncated, info
