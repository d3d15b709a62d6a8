"""The ``policy`` and ``telemetry`` sections of a mission: what flies and what the flight shows.

Example::

    parse(Policy, {"type": "expert", "avoid_gain": 0.5}, "policy")
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from flightlab.config import spec


@dataclass(frozen=True)
class Policy:
    """The policy to fly (see ``flightlab/policies.py``).

    ``goto``: go-to-goal. ``expert``: go-to-goal that circles around nearby agents and obstacles
    (the nominal control of the expert demonstrations). ``random``: uniform in the bounds.
    ``hazard``: full speed at the nearest other agent or obstacle (to attack the safety chain).
    """

    type: Literal["goto", "expert", "random", "hazard"] = "goto"
    #: goto/expert: forward speed per metre of distance to the goal, 1/s.
    k_v: float = spec(1.0, lo=0.0, lo_open=True)
    #: goto/expert/hazard: turn rate per radian of heading error, 1/s.
    k_omega: float = spec(2.0, lo=0.0, lo_open=True)
    #: expert: weight of the circulation around hazards, as a fraction of the top speed.
    avoid_gain: float = spec(1.0, lo=0.0)
    #: expert: distance beyond a hazard's keep-out radius where circulation starts, m.
    avoid_range_m: float = spec(0.5, lo=0.0, lo_open=True)


@dataclass(frozen=True)
class Telemetry:
    """What the flight shows and records."""

    #: Print a progress line on long runs.
    progress: bool = True
    #: Seconds of wall time between commits of the flight records (at most this much is lost).
    commit_every_s: float = spec(1.0, lo=0.0, lo_open=True, hi=60.0)
    #: Rerun: rate of the world view (positions, headings, radii, links), Hz; at most the
    #: control rate is used (the time series are logged every tick regardless).
    rerun_world_hz: float = spec(30.0, lo=0.0, lo_open=True, hi=1000.0)
    #: Rerun: flight time gathered before the per-tick data is sent in one batch
    #: (``send_columns``), s; a live viewer lags the flight by at most this.
    rerun_batch_s: float = spec(0.2, lo=0.0, lo_open=True, hi=10.0)
    #: Rerun: length of the trail drawn behind each agent, s of flight time.
    rerun_trail_s: float = spec(5.0, lo=0.0, hi=600.0)
