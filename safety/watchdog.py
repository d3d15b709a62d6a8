"""The watchdog: limits checked every tick, after the safety chain and before the command.

Each trip has a defined response, recorded as an event:

======================  ==========================================  ===========
trip                    when                                        response
======================  ==========================================  ===========
``deadline_overrun``    tick compute time > overrun_factor x period  ``WARN``;
                        ``max_consecutive_overruns`` in a row        ``LAND``
``tick_late``           a real-time tick started > late_tick_s       ``WARN``
                        after it was due (a stalled host, a long
                        tick before it)
``stale_state``         an agent's state older than stale_hold_s     ``HOLD``;
                        older than stale_land_s                      ``LAND``
``geofence``            an agent beyond B by more than the margin    ``LAND``
``link_lost``           a vehicle's link is down                     ``LAND``
``battery_low``         battery under battery_warn_v                 ``LAND``
``battery_critical``    battery under battery_critical_v             ``STOP``
``vehicle_locked``      a vehicle reports it is locked or crashed    ``STOP``
``estimate_bad``        a vehicle reports an untrusted estimate      ``HOLD``;
                        untrusted for estimate_land_s                ``LAND``
(a backend's report)    the plant's ``Health.reports`` (for example  as reported
                        ``mocap_rate``, ``mocap_jump``)
======================  ==========================================  ===========

``WARN`` flies on; ``HOLD`` commands every agent to stop (v = omega = 0) for this tick and flies
on; ``LAND`` ends the flight with a graceful landing; ``STOP`` ends it with an emergency stop of
the motors. ``LAND`` and ``STOP`` are unrecoverable: the flight is aborted.

Example::

    dog = Watchdog(mission)
    trips = dog.check(obs, compute_s=0.003, late_s=0.0)
    response = worst(trips)
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from flightlab.mission import Mission
from flightlab.plant import Observation


class Response(enum.IntEnum):
    """What the loop does about a trip, in increasing severity."""

    NONE = 0
    WARN = 1
    HOLD = 2
    LAND = 3
    STOP = 4


@dataclass(frozen=True)
class Trip:
    """One watchdog trip: its kind, the response, the agent (or None for all), and a message."""

    kind: str
    response: Response
    agent: int | None
    message: str


def worst(trips: Sequence[Trip]) -> Response:
    """The most severe response among ``trips`` (``NONE`` if empty)."""
    return max((t.response for t in trips), default=Response.NONE)


class Watchdog:
    """Checks the mission's watchdog limits. Its only state is the count of consecutive overruns
    and, per agent, since when (the observations' time) its estimate has been untrusted."""

    def __init__(self, mission: Mission) -> None:
        self.limits = mission.watchdog
        self.period_s = mission.dt_s
        ws = mission.workspace
        g = self.limits.geofence_margin_m
        self._fence = (ws.x[0] - g, ws.x[1] + g, ws.y[0] - g, ws.y[1] + g)
        self._overruns = 0
        self._untrusted_since = np.full(mission.n_agents, np.nan)

    def reset(self) -> None:
        """Forget the overrun streak and the untrusted estimates' start."""
        self._overruns = 0
        self._untrusted_since[:] = np.nan

    def check(self, obs: Observation, compute_s: float, late_s: float = 0.0) -> list[Trip]:
        """All trips for this tick, given the observation, the tick's compute time (s) and how
        long after it was due the tick started (s; 0 where the loop keeps no schedule)."""
        lim = self.limits
        trips: list[Trip] = []
        if lim.late_tick_s > 0.0 and late_s > lim.late_tick_s:
            trips.append(
                Trip(
                    "tick_late",
                    Response.WARN,
                    None,
                    f"tick started {late_s * 1e3:.0f} ms late (period "
                    f"{self.period_s * 1e3:.0f} ms, watchdog.late_tick_s {lim.late_tick_s:g} s): "
                    "the vehicles flew the last command meanwhile (a host that stalled the "
                    "loop, or a long tick before it); fly on a less loaded machine",
                )
            )
        budget = lim.overrun_factor * self.period_s
        if compute_s > budget:
            self._overruns += 1
            land = self._overruns >= lim.max_consecutive_overruns
            trips.append(
                Trip(
                    "deadline_overrun",
                    Response.LAND if land else Response.WARN,
                    None,
                    f"tick took {compute_s * 1e3:.2f} ms, budget {budget * 1e3:.2f} ms "
                    f"({self._overruns} in a row, limit {lim.max_consecutive_overruns})",
                )
            )
        else:
            self._overruns = 0
        h = obs.health
        for r in h.reports:
            trips.append(Trip(r.kind, Response[r.response.upper()], r.agent, r.message))
        x, y = obs.state[:, 0], obs.state[:, 1]
        f = self._fence
        battery = np.asarray(h.battery_v, float)
        age = np.asarray(obs.age_s, float)
        with np.errstate(invalid="ignore"):
            critical = np.isfinite(battery) & (battery < lim.battery_critical_v)
            low = np.isfinite(battery) & (battery < lim.battery_warn_v)
        outside = ~((f[0] <= x) & (x <= f[1]) & (f[2] <= y) & (y <= f[3]))
        untrusted = ~np.asarray(h.estimate_ok, bool)
        since = self._untrusted_since
        if since.shape != untrusted.shape:
            since = self._untrusted_since = np.full(untrusted.shape, np.nan)
        since[~untrusted] = np.nan
        since[untrusted & np.isnan(since)] = obs.t_s
        flagged = (
            np.asarray(h.locked, bool)
            | ~np.asarray(h.estimate_ok, bool)
            | ~np.asarray(h.link_ok, bool)
            | critical
            | low
            | (age > lim.stale_land_s)
            | (age > lim.stale_hold_s)
            | outside
        )
        # The checks below run for the agents with something to report only (in agent order,
        # each agent's trips in the table's order): a tick of a healthy swarm is a few array
        # operations, whatever the number of agents.
        for i in np.flatnonzero(flagged):
            i = int(i)
            if h.locked[i]:
                trips.append(Trip("vehicle_locked", Response.STOP, i, f"agent {i} is locked"))
            if untrusted[i]:
                for_s = obs.t_s - since[i]
                if for_s >= lim.estimate_land_s:
                    trips.append(
                        Trip(
                            "estimate_bad",
                            Response.LAND,
                            i,
                            f"agent {i} estimate untrusted for {for_s:.2f} s "
                            f"(watchdog.estimate_land_s {lim.estimate_land_s:g} s)",
                        )
                    )
                else:
                    trips.append(
                        Trip("estimate_bad", Response.HOLD, i, f"agent {i} estimate untrusted")
                    )
            if not h.link_ok[i]:
                trips.append(Trip("link_lost", Response.LAND, i, f"agent {i} link lost"))
            v = battery[i]
            if critical[i]:
                trips.append(
                    Trip("battery_critical", Response.STOP, i, f"agent {i} battery {v:.2f} V")
                )
            elif low[i]:
                trips.append(Trip("battery_low", Response.LAND, i, f"agent {i} battery {v:.2f} V"))
            a = age[i]
            if a > lim.stale_land_s:
                trips.append(
                    Trip("stale_state", Response.LAND, i, f"agent {i} state {a:.3f} s old")
                )
            elif a > lim.stale_hold_s:
                trips.append(
                    Trip("stale_state", Response.HOLD, i, f"agent {i} state {a:.3f} s old")
                )
            if outside[i]:
                trips.append(
                    Trip("geofence", Response.LAND, i, f"agent {i} at ({x[i]:.2f}, {y[i]:.2f}) m")
                )
        return trips
