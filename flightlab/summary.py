"""The flight summary: figures accumulated tick by tick, written as ``summary.json``.

Violations are counted in ticks: ``violations["collision"]`` is the number of recorded ticks whose
observed state violates at least one collision constraint (likewise for the other types), so the
figures can be recomputed from the records alone (see ``tests/test_fly.py``). A tick where some
agent's state is not trusted (its estimate jumped, for example) says nothing about what happened:
it is counted in ``untrusted_ticks``, its violations in ``untrusted_violations`` and not in
``violations``, and its separations and clearances are left out of the extremes.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

from flightlab.mission import Mission
from safety.constraints import CONSTRAINT_TYPES, SafeZone, obstacle_distances, separations


class SummaryAccumulator:
    """Collects the summary's figures from every recorded tick."""

    def __init__(self, mission: Mission, layer_names: tuple[str, ...]) -> None:
        self.mission = mission
        self.zone = SafeZone(mission.zone)
        self.layer_names = layer_names
        self.violations = dict.fromkeys(CONSTRAINT_TYPES, 0)
        self.untrusted_violations = dict.fromkeys(CONSTRAINT_TYPES, 0)
        self.untrusted_ticks = 0
        self.interventions = dict.fromkeys(layer_names, 0)
        self.reasons: Counter[str] = Counter()
        self.trips: Counter[str] = Counter()
        self.min_sep = np.inf
        self.max_sep = -np.inf
        self.min_clear = np.inf
        self.compute: list[float] = []
        self.layer_time: dict[str, list[float]] = {name: [] for name in layer_names}
        self.deadline_misses = 0
        self.holds = 0
        self.episodes: list[dict[str, Any]] = []
        self.ticks = 0
        self.steps = 0
        radii = np.array([o.radius_m for o in mission.obstacles], dtype=float)
        self._centres = np.array([o.centre for o in mission.obstacles], dtype=float).reshape(-1, 2)
        self._radii = radii

    def add_state(self, state: np.ndarray, trusted: np.ndarray | None = None) -> None:
        """A recorded state (every row, terminal rows included); ``trusted`` ``(N,)``: whether
        each agent's state is trusted (None: all are)."""
        self.ticks += 1
        if trusted is not None and not np.all(trusted):
            self.untrusted_ticks += 1
            for kind, amount in self.zone.violations(state).items():
                if amount > 0.0:
                    self.untrusted_violations[kind] += 1
            return
        for kind, amount in self.zone.violations(state).items():
            if amount > 0.0:
                self.violations[kind] += 1
        if state.shape[0] > 1:
            sep = separations(state)
            self.min_sep = min(self.min_sep, float(sep.min()))
            self.max_sep = max(self.max_sep, float(sep.max()))
        if len(self._radii):
            clear = obstacle_distances(state, self._centres) - self._radii
            self.min_clear = min(self.min_clear, float(clear.min()))

    def add_step(
        self,
        compute_s: float,
        deadline_met: bool,
        intervened: list[str],
        reasons: list[str],
        hold: bool,
        layer_times: dict[str, float] | None = None,
    ) -> None:
        """A tick where an action was taken (``layer_times``: seconds per layer)."""
        self.steps += 1
        for name, t in (layer_times or {}).items():
            self.layer_time[name].append(t)
        self.compute.append(compute_s)
        self.deadline_misses += not deadline_met
        self.holds += hold
        for name, reason in zip(intervened, reasons):
            self.interventions[name] += 1
            self.reasons[f"{name}:{reason}"] += 1

    def add_trip(self, kind: str) -> None:
        """A watchdog trip."""
        self.trips[kind] += 1

    def add_episode(
        self, episode: int, steps: int, ret: float, success: bool, outcome: str
    ) -> None:
        """The end of an episode."""
        self.episodes.append(
            {
                "episode": episode,
                "steps": steps,
                "return": ret,
                "success": success,
                "outcome": outcome,
            }
        )

    def summary(self, **extra: Any) -> dict[str, Any]:
        """The summary as plain data."""
        c = np.array(self.compute) if self.compute else np.zeros(1)
        n_ep = len(self.episodes)

        def finite(x: float) -> float | None:
            return float(x) if np.isfinite(x) else None

        return {
            "mission": self.mission.name,
            **extra,
            "episodes": n_ep,
            "steps": self.steps,
            "ticks": self.ticks,
            "success_rate": (sum(e["success"] for e in self.episodes) / n_ep) if n_ep else 0.0,
            "deadlocks": sum(e["outcome"] == "deadlock" for e in self.episodes),
            "violations": dict(self.violations),
            "violation_ticks": sum(self.violations.values()),
            "untrusted_ticks": self.untrusted_ticks,
            "untrusted_violations": dict(self.untrusted_violations),
            "min_separation_m": finite(self.min_sep),
            "max_separation_m": finite(self.max_sep),
            "min_obstacle_clearance_m": finite(self.min_clear),
            "interventions": dict(self.interventions),
            "intervention_reasons": dict(self.reasons),
            "watchdog_trips": dict(self.trips),
            "watchdog_holds": self.holds,
            "tick_compute_s": {
                "p50": float(np.percentile(c, 50)),
                "p99": float(np.percentile(c, 99)),
                "max": float(c.max()),
            },
            "deadline_misses": self.deadline_misses,
            "layer_time_s": {
                name: {"p50": float(np.percentile(t, 50)), "p99": float(np.percentile(t, 99))}
                for name, t in self.layer_time.items()
                if t
            },
            "episode_results": self.episodes,
        }
