"""The policy's observation of a joint state, normalised, for TD3 and the gymnasium environment.

Layout (all positions divided by ``L``, the half-diagonal of the workspace, m):

    for each agent i:        (g_i - p_i) / L (2), the same offset in the agent's body frame (2),
                             cos th_i, sin th_i (2), p_i / L (2)
    for each pair i < j:     (p_j - p_i) / L (2)
    for each agent, obstacle: (c_k - p_i) / L (2)
    if the reward charges for time (``reward.c_t > 0``): the share of the step budget left,
    (max_steps - t) / max_steps (1)

so ``obs_dim = 8 N + 2 P + 2 N K (+ 1)``. The reward's ``-c_t t`` makes the value of a state
depend on the step, so the policy sees the step too. The body-frame goal offset makes "turn towards the goal" a
nearly linear function of the input. World-frame offsets keep the map smooth (no angle wraps);
the goal offset is what the task is about, the pair offsets are what the constraints are about.

Example::

    obs = observe(mission, states)      # states (..., N, 3) -> (..., obs_dim)
"""

from __future__ import annotations

import math

import numpy as np

from flightlab.mission import Mission
from safety.constraints import pair_indices


def scale_m(mission: Mission) -> float:
    """``L``: half the workspace diagonal, m."""
    ws = mission.workspace
    return 0.5 * math.hypot(ws.x[1] - ws.x[0], ws.y[1] - ws.y[0])


def timed(mission: Mission) -> bool:
    """Whether the observation holds the step (the reward charges for time)."""
    return mission.reward.c_t > 0.0


def obs_dim(mission: Mission) -> int:
    """Size of the observation vector."""
    n = mission.n_agents
    return 8 * n + n * (n - 1) + 2 * n * len(mission.obstacles) + int(timed(mission))


def observe(
    mission: Mission, state: np.ndarray, t_step: np.ndarray | int | None = None
) -> np.ndarray:
    """The observation of states ``(..., N, 3)`` after ``t_step`` steps of their episode (needed
    when the reward charges for time): ``(..., obs_dim)`` float32."""
    state = np.asarray(state, float)
    inv = 1.0 / scale_m(mission)
    pos = state[..., :2]
    lead = state.shape[:-2]
    off = (mission.goals - pos) * inv
    c, s = np.cos(state[..., 2:3]), np.sin(state[..., 2:3])
    body = np.concatenate(
        [c * off[..., :1] + s * off[..., 1:], -s * off[..., :1] + c * off[..., 1:]], -1
    )
    parts = [off, body, c, s, pos * inv]
    per_agent = np.concatenate(parts, axis=-1).reshape(lead + (-1,))
    i, j = pair_indices(mission.n_agents)
    pairs = ((pos[..., j, :] - pos[..., i, :]) * inv).reshape(lead + (-1,))
    out = [per_agent, pairs]
    if mission.obstacles:
        centres = np.array([o.centre for o in mission.obstacles], float)
        out.append(((centres - pos[..., :, None, :]) * inv).reshape(lead + (-1,)))
    if timed(mission):
        if t_step is None:
            raise ValueError("this mission's observation holds the step: pass t_step")
        t_max = mission.episodes.max_steps
        left = (t_max - np.asarray(t_step, float)) / t_max
        out.append(np.broadcast_to(left, lead)[..., None])
    return np.concatenate(out, axis=-1).astype(np.float32)
