"""Perturbed episode starts, inside the safe set of the filter that will fly them.

The expert's demonstrations, the training episodes, their evaluations and the gymnasium
environment all start from the mission's starts plus seeded noise, drawn here::

    barriers = start_barriers(mission)
    start = sample_start(mission, rng, noise_m=0.1, heading_rad=0.3, barriers=barriers)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from flightlab.mission import Mission
from flightlab.settings.safety import CbfLayer
from safety.barriers import Barrier, LookaheadBarriers

#: Draws before a start falls back to the mission's own (which the mission check keeps inside).
START_TRIES = 100


def start_barriers(mission: Mission, extra: Sequence[Barrier] = ()) -> list[Barrier]:
    """The barriers a start must satisfy: the analytic look-ahead barriers at the look-ahead of
    the mission's CBF layer (0.05 m without one), and ``extra`` (a learned CBF's)."""
    ahead = [s.lookahead_m for s in mission.safety.chain if isinstance(s, CbfLayer)]
    return [LookaheadBarriers(mission.zone, ahead[0] if ahead else 0.05), *extra]


def sample_start(
    mission: Mission,
    rng: np.random.Generator,
    noise_m: float,
    heading_rad: float,
    barriers: Sequence[Barrier],
    tries: int = START_TRIES,
) -> np.ndarray:
    """One start ``(N, 3)``: the mission's, its positions moved by Gaussian noise of std
    ``noise_m`` (m) and its headings by uniform noise of half-width ``heading_rad`` (rad),
    accepted where every barrier is non-negative; the mission's own after ``tries`` rejections.
    """
    if noise_m == 0.0 and heading_rad == 0.0:
        return mission.starts
    for _ in range(tries):
        cand = mission.starts.copy()
        cand[:, :2] += rng.normal(0.0, noise_m, cand[:, :2].shape)
        cand[:, 2] += rng.uniform(-heading_rad, heading_rad, mission.n_agents)
        if all(b.evaluate(cand)[0].min() >= 0.0 for b in barriers):
            return cand
    return mission.starts
