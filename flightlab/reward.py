"""The paper's reward (section IV-A), term for term, vectorised over leading batch dimensions.

    r = -c_n                       if any agent is outside the workspace boundary B
        c_p / sum_i d_i            if all are inside B and some agent is farther than delta from its goal
        r_goal - c_t * t_step      if every agent is within delta of its goal

``d_i`` is agent i's distance to its goal (m) and ``t_step`` the number of steps taken so far.
"""

from __future__ import annotations

import numpy as np

from flightlab.mission import Mission


def goal_distances(mission: Mission, state: np.ndarray) -> np.ndarray:
    """Distance of every agent to its goal, ``(..., N)``, m."""
    return np.linalg.norm(np.asarray(state)[..., :2] - mission.goals, axis=-1)


def outside_workspace(mission: Mission, state: np.ndarray) -> np.ndarray:
    """True where any agent lies outside B, shape: the state's leading shape."""
    ws = mission.workspace
    x, y = np.asarray(state)[..., 0], np.asarray(state)[..., 1]
    out = (x < ws.x[0]) | (x > ws.x[1]) | (y < ws.y[0]) | (y > ws.y[1])
    return out.any(axis=-1)


def all_at_goal(mission: Mission, state: np.ndarray) -> np.ndarray:
    """True where every agent is within ``delta_m`` of its goal."""
    return (goal_distances(mission, state) <= mission.reward.delta_m).all(axis=-1)


def reward(mission: Mission, state: np.ndarray, t_step: np.ndarray | int) -> np.ndarray:
    """The reward for arriving in ``state`` ``(..., N, 3)`` after ``t_step`` steps."""
    r = mission.reward
    d = goal_distances(mission, state)
    progress = r.c_p / np.maximum(d.sum(axis=-1), 1e-9)
    at_goal = r.r_goal - r.c_t * np.asarray(t_step, dtype=float)
    out = np.where((d <= r.delta_m).all(axis=-1), at_goal, progress)
    return np.where(outside_workspace(mission, state), -r.c_n, out)
