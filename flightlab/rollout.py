"""Episodes of a task flown in E simulated environments at once, through a batched safety chain.

Training's rollout. Every step observes all running environments (``task.observe``), asks the
policy for their proposals, filters them with the chain's ``apply_batch`` (each layer takes
``(E, N, 3)`` states and ``(E, N, 2)`` actions and returns per-environment reasons), steps the
vectorised simulator and asks the task what the new states mean (reward, terminated, truncated).
An environment whose episode ends starts the next one at once, until ``len(starts)`` episodes
are flown, so the batch stays full.

The control loop flies one environment through the same :class:`~flightlab.task.Task`; the
single-environment chain (``SafetyChain.apply``) is what each environment of the batch gets
(tested in ``tests/test_task.py``).

Example::

    rollout = BatchRollout(Task(mission), create_vec_sim("sim", mission, 64), chain)
    episodes = rollout.run(starts, act=lambda obs: policy(obs), on_step=buffer_add)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

import numpy as np

from flightlab.policies import goto_action
from flightlab.task import GOAL, Task
from safety.constraints import CONSTRAINT_TYPES, SafeZone
from safety.layers import PASS, SafetyChain


class VecPhysics(Protocol):
    """What the rollout needs of a vectorised simulator (``drivers.sim.VecSim``)."""

    n_envs: int
    state: np.ndarray

    def reset(self, starts: np.ndarray | None = None, mask: np.ndarray | None = None) -> np.ndarray:
        """Put the environments where ``mask`` is true at ``starts`` ``(E, N, 3)``."""
        ...

    def step(self, action: np.ndarray) -> np.ndarray:
        """Step every environment with ``action`` ``(E, N, 2)``; the observed states."""
        ...


class Step(NamedTuple):
    """One step of the running environments ``envs`` (their episode indices: ``episodes``)."""

    envs: np.ndarray
    episodes: np.ndarray
    obs: np.ndarray
    state: np.ndarray
    proposed: np.ndarray
    executed: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    next_state: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray


#: ``act(obs, envs)``: the proposals ``(k, N, 2)`` for observations ``(k, obs_dim)`` of the
#: environments ``envs``.
ActFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def new_stats() -> dict[str, Any]:
    """An episode's metrics before its first step."""
    return {
        "return": 0.0,
        "steps": 0,
        "success": False,
        "outcome": "",
        "violations": dict.fromkeys(CONSTRAINT_TYPES, 0),
        "interventions": {},
    }


class BatchRollout:
    """Flies a task's episodes in the environments of ``sim`` through ``chain`` (batched)."""

    def __init__(self, task: Task, sim: VecPhysics, chain: SafetyChain) -> None:
        self.task = task
        self.sim = sim
        self.chain = chain
        self.zone = SafeZone(task.mission.zone)

    def run(
        self,
        starts: np.ndarray,
        act: ActFn,
        on_step: Callable[[Step], None] | None = None,
    ) -> list[dict[str, Any]]:
        """Fly one episode from each start ``(n, N, 3)``; their metrics, in the starts' order.

        ``on_step`` sees every step of the running environments (to fill a replay buffer).
        """
        task, sim = self.task, self.sim
        n_envs, n = sim.n_envs, len(starts)
        stats = [new_stats() for _ in range(n)]
        returns = np.zeros(n)
        steps = np.zeros(n, int)
        violations = {kind: np.zeros(n, int) for kind in CONSTRAINT_TYPES}
        episode = np.full(n_envs, -1)  # the episode each environment flies (-1: none)
        t_step = np.zeros(n_envs, int)
        first = min(n_envs, n)
        begin = np.zeros(n_envs, bool)
        begin[:first] = True
        episode[:first] = np.arange(first)
        padded = np.broadcast_to(task.mission.starts, sim.state.shape).copy()
        padded[:first] = starts[:first]
        self.chain.reset()
        state = sim.reset(padded, begin)
        launched = first
        while (episode >= 0).any():
            envs = np.flatnonzero(episode >= 0)
            obs = task.observe(state[envs], t_step[envs])
            proposed = np.asarray(act(obs, envs), float)
            result = self.chain.apply_batch(state[envs], proposed)
            executed = np.zeros(sim.state.shape[:-1] + (2,))
            executed[envs] = result.action
            next_all = sim.step(executed)
            t_step[envs] += 1
            next_state = next_all[envs]
            out = task.outcome(next_state, t_step[envs], state[envs])
            viol = self.zone.violations(next_state)
            if on_step is not None:
                on_step(
                    Step(
                        envs,
                        episode[envs],
                        obs,
                        state[envs],
                        proposed,
                        result.action,
                        out.reward,
                        task.observe(next_state, t_step[envs]),
                        next_state,
                        out.terminated,
                        out.truncated,
                    )
                )
            for names, reasons in zip(result.names, result.reasons):
                for k in np.flatnonzero(reasons != PASS):
                    counts = stats[episode[envs[k]]]["interventions"]
                    key = f"{names}:{reasons[k]}"
                    counts[key] = counts.get(key, 0) + 1
            done = out.done
            ep = episode[envs]
            returns[ep] += out.reward
            steps[ep] += 1
            for kind in CONSTRAINT_TYPES:
                violations[kind][ep] += viol[kind] > 0.0
            for k in np.flatnonzero(done):
                st = stats[ep[k]]
                st["success"] = out.reason[k] == GOAL
                d = task.goal_distances(next_state[k])
                st["final_goal_distance_m"] = [round(float(x), 3) for x in d]
                st["outcome"] = out.reason[k]
            state = next_all.copy()
            ended = envs[done]
            if len(ended):
                # Environments whose episode ended start the next ones, while starts remain.
                nxt = np.arange(launched, min(launched + len(ended), n))
                episode[ended] = -1
                if len(nxt):
                    restart = ended[: len(nxt)]
                    episode[restart] = nxt
                    t_step[restart] = 0
                    padded[restart] = starts[nxt]
                    mask = np.zeros(n_envs, bool)
                    mask[restart] = True
                    state[mask] = sim.reset(padded, mask)[mask]
                    launched += len(nxt)
        for i, st in enumerate(stats):
            st["return"] = float(returns[i])
            st["steps"] = int(steps[i])
            st["violations"] = {kind: int(violations[kind][i]) for kind in CONSTRAINT_TYPES}
        return stats


def goto_success(task: Task, sim: VecPhysics, chain: SafetyChain, starts: np.ndarray) -> float:
    """Success rate of go-to-goal (the mission's ``policy.k_v``, ``policy.k_omega``) flown through
    ``chain`` from ``starts``. A learned CBF whose safe set misses the relative positions a
    mission passes through holds the agents back whatever a policy proposes; this measures it
    (more ``training.demo_episodes`` widen that set)."""
    m = task.mission
    low, high = m.actions.low, m.actions.high

    def act(obs: np.ndarray, envs: np.ndarray) -> np.ndarray:
        return goto_action(sim.state[envs], m.goals, m.policy.k_v, m.policy.k_omega, low, high)

    episodes = BatchRollout(task, sim, chain).run(starts, act)
    return float(np.mean([e["success"] for e in episodes]))
