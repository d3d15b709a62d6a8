"""The ``safety`` and ``watchdog`` sections of a mission: the safety chain's layers and the
watchdog's limits (the layers themselves are built from these by ``safety/chain.py``).

Example::

    safety = parse_safety({"chain": [{"layer": "cbf", "lookahead_m": 0.05}, {"layer": "shield"}]})
    safety.chain[0].alpha                   # "linear"
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

from flightlab.config import join, parse, short_repr, spec
from flightlab.errors import ConfigError


@dataclass(frozen=True)
class WatchdogLimits:
    """Limits the watchdog enforces every tick (see ``safety/watchdog.py`` for the responses)."""

    #: A tick whose compute time exceeds the period by this factor is an overrun.
    overrun_factor: float = spec(1.0, lo=0.0, lo_open=True)
    #: This many consecutive overruns end the flight (land); fewer only warn.
    max_consecutive_overruns: int = spec(5, lo=1)
    #: A real-time tick that starts this long (s) after it was due warns (``tick_late``): the
    #: host did not run the loop, and the vehicles flew the last command meanwhile. 0: off.
    late_tick_s: float = spec(0.15, lo=0.0)
    #: State older than this (s) holds a safe command for the tick.
    stale_hold_s: float = spec(0.2, lo=0.0, lo_open=True)
    #: State older than this (s) ends the flight (land).
    stale_land_s: float = spec(1.0, lo=0.0, lo_open=True)
    #: An agent this far (m) outside B trips the geofence: stop and land.
    geofence_margin_m: float = spec(0.3, lo=0.0)
    #: An agent's estimate untrusted (``estimate_bad``: a jump, a disagreement with the commanded
    #: motion, a motion-capture jump) holds every agent; untrusted this long (s) lands.
    estimate_land_s: float = spec(2.0, lo=0.0)
    #: Battery below this (V) lands the vehicles gracefully.
    battery_warn_v: float = spec(3.8, lo=0.0)
    #: Battery below this (V) stops immediately.
    battery_critical_v: float = spec(3.7, lo=0.0)
    #: Deadlock detection (``flightlab/deadlock.py``), s: the episode ends with outcome
    #: ``deadlock`` when over this window no agent away from its goal got
    #: ``deadlock_progress_m`` closer to it while the safety chain kept rewriting (on at least
    #: half of the window's ticks) the proposals of agents that steadily asked for that much
    #: progress. The vehicles hover as at any episode's end; the flight goes on to the next
    #: episode. 0: off.
    deadlock_window_s: float = spec(5.0, lo=0.0)
    #: The least progress toward a goal over the window that counts, m (also the least progress
    #: an agent's proposals must ask for over the window to count as blocked).
    deadlock_progress_m: float = spec(0.05, lo=0.0, lo_open=True)

    def __post_init__(self) -> None:
        if self.stale_land_s < self.stale_hold_s:
            raise ConfigError("stale_land_s", "must be at least stale_hold_s")
        if self.battery_critical_v > self.battery_warn_v:
            raise ConfigError("battery_critical_v", "must not exceed battery_warn_v")


@dataclass(frozen=True)
class PassthroughLayer:
    """A layer that never changes the action (a placeholder slot in the chain)."""

    layer: Literal["passthrough"] = "passthrough"


@dataclass(frozen=True)
class BoundsLayer:
    """Clip the proposed action into the mission's action bounds, recording when it had to."""

    layer: Literal["bounds"] = "bounds"


@dataclass(frozen=True)
class CbfLayer:
    """The CBF-QP filter (``safety/cbf.py``) over the mission's analytic barriers."""

    layer: Literal["cbf"] = "cbf"
    #: Which barrier: ``analytic`` (the geometric safe zone on look-ahead points) or ``learned``
    #: (the learned pairwise h of ``checkpoint`` for collision and connectivity, analytic rows
    #: for obstacles and the boundary).
    barrier: Literal["analytic", "learned"] = "analytic"
    #: The learned CBF checkpoint (``flightlab cbf fit``), relative to the working directory.
    checkpoint: str | None = None
    #: Distance of the look-ahead point ahead of each agent, m (see ``safety/barriers.py``).
    lookahead_m: float = spec(0.05, lo=0.0, lo_open=True, hi=1.0)
    #: The extended class-K function alpha: ``linear`` (gain h) or ``cubic`` (gain h^3).
    alpha: Literal["linear", "cubic"] = "linear"
    #: Gain of alpha, 1/s (linear) or 1/(s m^2) (cubic).
    alpha_gain: float = spec(2.0, lo=0.0, lo_open=True)
    #: Weight of the squared slack of the relaxed QP (solved only when the hard one is
    #: infeasible), in units of the scaled inputs (see ``safety/cbf.py``).
    slack_weight: float = spec(100.0, lo=0.0, lo_open=True, hi=1e4)
    #: Deadlock resolution by circulation (see ``safety/cbf.py``): where the proposal runs into
    #: a row that couples agents, the QP's reference gets that blocked look-ahead speed times
    #: this gain, turned clockwise about the neighbour, so that agents pushing into each other
    #: pass on one side instead of stopping for good. Dimensionless; 0 turns it off (the plain
    #: minimal-change QP). Only the objective changes, never the constraints.
    circulation_gain: float = spec(1.0, lo=0.0, hi=10.0)
    #: Add the sampled-data margin (``safety.barriers.sampled_data_margin``) to every analytic
    #: row, so that h stays >= 0 at every tick of the loop, not only in continuous time.
    sampled_margin: bool = True
    #: Observation latency plus actuation lag of the plant that the margin covers, s (the sim's
    #: ``latency_s + lag_tau_s``; a Crazyflie's log period plus its tracking lag).
    delay_s: float = spec(0.0, lo=0.0, hi=1.0)
    #: Which rows enter the QP: ``sparse``, only those that can bind (pairs of agents close
    #: enough to collide, or far enough to lose each other, and agents near an obstacle or the
    #: boundary; found with a k-d tree, see ``docs/safety-chain.md``), or ``dense``, every row
    #: (every pair of agents). Both give the same action (tested); sparse grows with the agents,
    #: dense with the pairs. The learned barrier always flies dense.
    pairs: Literal["sparse", "dense"] = "sparse"


@dataclass(frozen=True)
class ShieldLayer:
    """The predictive shield (``safety/shield.py``): H-step look-ahead with resampling."""

    layer: Literal["shield"] = "shield"
    #: Look-ahead horizon H, steps.
    horizon: int = spec(10, lo=1, hi=1000)
    #: Standard deviation of the resampling noise, as a fraction of each input's range.
    noise_std: float = spec(0.3, lo=0.0)
    #: Candidates tried before falling back to stopping every agent.
    max_tries: int = spec(64, lo=1, hi=100_000)
    #: Seed of the resampling noise (default: the mission's seed).
    seed: int | None = None
    #: Which pairs the look-ahead checks: ``sparse``, only pairs that can collide (or lose each
    #: other) within the horizon, or ``dense``, every pair. Both accept the same candidates.
    pairs: Literal["sparse", "dense"] = "sparse"


LAYER_TYPES: dict[str, type] = {
    "passthrough": PassthroughLayer,
    "bounds": BoundsLayer,
    "cbf": CbfLayer,
    "shield": ShieldLayer,
}
LayerSpec = PassthroughLayer | BoundsLayer | CbfLayer | ShieldLayer


@dataclass(frozen=True)
class Safety:
    """The safety chain: layers applied in order to the policy's proposal, before the watchdog."""

    chain: tuple[LayerSpec, ...] = (BoundsLayer(),)


def parse_safety(data: Any) -> Safety:
    """The ``safety`` section alone, validated (each chain entry by its ``layer`` key's class).

    The cross-checks against the rest of the mission run on the whole mission: a CBF's look-ahead
    against the constraints when the ``Mission`` is built, the starts inside its safe set in
    ``safety.chain.check_starts``.
    """
    if not isinstance(data, dict) or "chain" not in data:
        return parse(Safety, data, "safety")
    chain = data["chain"]
    if not isinstance(chain, list):
        raise ConfigError("safety.chain", f"must be a list of layers, got {short_repr(chain)}")
    layers = []
    for i, entry in enumerate(chain):
        path = join("safety.chain", i)
        if not isinstance(entry, dict) or "layer" not in entry:
            raise ConfigError(
                path, f"must be a mapping with a 'layer' key, got {short_repr(entry)}"
            )
        kind = entry["layer"]
        if not isinstance(kind, str) or kind not in LAYER_TYPES:
            raise ConfigError(
                join(path, "layer"),
                f"unknown layer {short_repr(kind)}; known: {', '.join(LAYER_TYPES)}",
            )
        layers.append(parse(LAYER_TYPES[kind], entry, path))
    rest = {k: v for k, v in data.items() if k != "chain"}
    return dataclasses.replace(parse(Safety, rest, "safety"), chain=tuple(layers))
