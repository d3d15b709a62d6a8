"""A recorded flight's ticks as replay transitions, with the task's rewards and terminations.

The expert's demonstrations and the flights a lab records (sim or hardware) are read back as
``(obs, executed, proposed, reward, next_obs, terminated)`` rows; rewards and terminations are
recomputed by the mission's :class:`~flightlab.task.Task`, exactly as simulated training
computes them::

    n = add_transitions(buffer, mission, load_records(run_dir))
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flightlab.mission import Mission
from flightlab.task import Task
from flightlab.td3 import NStepWriter, ReplayBuffer, from_action


def add_transitions(buffer: ReplayBuffer, mission: Mission, rec: Any) -> int:
    """Add a recorded flight's transitions (executed actions; rewards and terminations recomputed
    by the mission's :class:`~flightlab.task.Task`, as in simulated training) to ``buffer``;
    returns how many."""
    low, high = mission.actions.low, mission.actions.high
    a_rows = np.flatnonzero(
        (rec.episode[:-1] == rec.episode[1:]) & np.isfinite(rec.executed[:-1]).all(axis=(1, 2))
    )
    if len(a_rows) == 0:
        return 0
    b_rows = a_rows + 1
    s, s2 = rec.state[a_rows], rec.state[b_rows]
    task = Task(mission)
    out = task.outcome(s2, rec.step[b_rows], s)
    rows = (
        task.observe(s, rec.step[a_rows]),
        from_action(rec.executed[a_rows], low, high),
        from_action(np.nan_to_num(rec.proposed[a_rows]), low, high),
        out.reward,
        task.observe(s2, rec.step[b_rows]),
        out.terminated.astype(np.float32),
    )
    cfg = mission.td3
    if cfg.n_step == 1:
        buffer.add(*rows)
        return len(a_rows)
    # n-step transitions: a run of consecutive transitions ends where the episode does, or where
    # a tick without an executed action interrupts it.
    last = np.append(b_rows[:-1] != a_rows[1:], True) | out.terminated
    writer = NStepWriter(buffer, cfg.n_step, cfg.gamma, 1)
    env = np.zeros(1, int)
    for k in range(len(a_rows)):
        writer.add(env, *(r[k : k + 1] for r in rows), last[k : k + 1])
    return len(a_rows)
