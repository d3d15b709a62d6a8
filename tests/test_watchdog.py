"""Every watchdog trip, exercised with the injected clock and the simulator's fault knobs."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.sim import SimPlant
from flightlab.cli import main
from flightlab.clock import ManualClock
from flightlab.plant import Health, Observation, Phase
from flightlab.policies import GoToGoal
from flightlab.records import TERMINAL_ABORTED, TERMINAL_OUTSIDE, load_records
from flightlab.runner import run_flight
from safety.watchdog import Response, Watchdog
from tests.conftest import ROOT, make_mission, mission_data


class SlowPolicy(GoToGoal):
    """Go-to-goal that takes ``extra_s`` of (manual) clock time on chosen ticks."""

    def __init__(self, mission, clock, extra_s, every=1):
        super().__init__(mission)
        self.clock, self.extra_s, self.every, self.k = clock, extra_s, every, 0

    def act(self, obs):
        self.k += 1
        if self.k % self.every == 0:
            self.clock.advance(self.extra_s)
        return super().act(obs)


class Straight:
    """Full speed ahead, no turning."""

    def __init__(self, mission):
        self.a = np.tile([mission.actions.v[1], 0.0], (mission.n_agents, 1))

    def reset(self, episode):
        pass

    def act(self, obs):
        return self.a


def fly(mission, tmp_path, policy=None, clock=None, pacing="lockstep"):
    clock = clock or ManualClock()
    plant = SimPlant.from_mission(mission, clock=clock)
    policy = policy or GoToGoal(mission)
    result = run_flight(mission, plant, policy, tmp_path / "run", clock=clock, pacing=pacing)
    return result, load_records(tmp_path / "run"), plant


def kinds(records, response=None):
    return [e["kind"] for e in records.events if response is None or e["response"] == response]


def test_single_overruns_warn_and_fly_on(tmp_path):
    m = make_mission(episodes={"count": 1, "max_steps": 40})
    clock = ManualClock()
    policy = SlowPolicy(m, clock, extra_s=2 * m.dt_s, every=2)  # every other tick is late
    result, rec, _ = fly(m, tmp_path, policy, clock)
    assert result.outcome == "completed"
    assert result.summary["watchdog_trips"]["deadline_overrun"] == 20
    assert result.summary["deadline_misses"] == 20
    assert set(kinds(rec, "warn")) == {"deadline_overrun"}
    assert int((~rec.deadline_met).sum()) == 20


class StallingClock(ManualClock):
    """A manual clock whose ``stall_at``-th sleep wakes ``stall_s`` late (a stalled host)."""

    def __init__(self, stall_at, stall_s):
        super().__init__()
        self.stall_at, self.stall_s, self.sleeps = stall_at, stall_s, 0

    def sleep_until(self, t_s):
        self.sleeps += 1
        super().sleep_until(t_s + (self.stall_s if self.sleeps == self.stall_at else 0.0))


@pytest.mark.parametrize("late_tick_s", [0.15, 0.0])
def test_a_tick_the_host_started_late_warns_once_and_flies_on(tmp_path, late_tick_s):
    """The host wakes the real-time loop 0.4 s late before its 11th tick: that tick warns,
    naming how late it was; the one after is back on its (re-anchored) schedule. Nothing
    warns where the check is off."""
    m = make_mission(episodes={"count": 1, "max_steps": 40}, watchdog={"late_tick_s": late_tick_s})
    clock = StallingClock(stall_at=10, stall_s=0.4)
    result, rec, _ = fly(m, tmp_path, clock=clock, pacing="realtime")
    assert result.outcome == "completed" and result.summary["deadline_misses"] == 0
    late = [e for e in rec.events if e["kind"] == "tick_late"]
    if late_tick_s == 0.0:
        assert late == [] and "tick_late" not in result.summary["watchdog_trips"]
        return
    assert len(late) == 1 and late[0]["response"] == "warn" and late[0]["tick"] == 10
    assert late[0]["message"].startswith("tick started 400 ms late (period 50 ms")
    assert late[0]["t_s"] == pytest.approx(10 * m.dt_s + 0.4)  # due at 0.5 s, started at 0.9 s


def test_a_long_tick_is_an_overrun_and_the_tick_after_it_late(tmp_path):
    """In real time a tick that computes for 0.3 s is an overrun, and the next one starts late;
    in lockstep (no schedule) it is only the overrun."""
    m = make_mission(episodes={"count": 1, "max_steps": 40})
    for pacing, expect in (
        ("realtime", ["deadline_overrun", "tick_late"]),
        ("lockstep", ["deadline_overrun"]),
    ):
        clock = ManualClock()
        policy = SlowPolicy(m, clock, extra_s=0.3, every=15)
        result, rec, _ = fly(m, tmp_path / pacing, policy, clock, pacing=pacing)
        assert result.outcome == "completed"
        assert kinds(rec, "warn") == expect * 2, pacing  # ticks 15 and 30 (and 16, 31)


def test_consecutive_overruns_land(tmp_path):
    m = make_mission()
    clock = ManualClock()
    result, rec, plant = fly(m, tmp_path, SlowPolicy(m, clock, extra_s=2 * m.dt_s), clock)
    limit = m.watchdog.max_consecutive_overruns
    assert result.outcome == "aborted"
    assert "in a row" in result.reason
    assert kinds(rec, "warn") == ["deadline_overrun"] * (limit - 1)
    assert kinds(rec, "land") == ["deadline_overrun"]
    assert rec.terminal[-1] == TERMINAL_ABORTED
    assert plant.phase is Phase.CLOSED


def test_stale_state_holds_then_lands(tmp_path):
    m = make_mission(sim={"faults": {"agent": 1, "state_frozen_at_s": 0.5}})
    result, rec, plant = fly(m, tmp_path)
    assert result.outcome == "aborted"
    held = rec.hold
    assert held.any()
    # Held ticks command every agent to stop, and start once the age exceeds stale_hold_s.
    np.testing.assert_array_equal(rec.executed[held], 0.0)
    age = rec.t_s - rec.stamp[:, 1]
    assert np.all(age[held] > m.watchdog.stale_hold_s)
    assert np.all(age[~held & (rec.terminal == 0)] <= m.watchdog.stale_hold_s + 1e-9)
    assert kinds(rec, "land") == ["stale_state"]
    assert age[-1] > m.watchdog.stale_land_s
    assert plant.phase is Phase.CLOSED and np.all(plant._vel == 0)


NO_CHAIN = {"chain": [{"layer": "bounds"}]}


def test_leaving_the_workspace_ends_the_episode(tmp_path):
    m = make_mission(safety=NO_CHAIN)
    result, rec, _ = fly(m, tmp_path, Straight(m))
    assert result.outcome == "completed"
    # Every episode ends as it leaves B (none is cut short by the geofence).
    assert list(rec.terminal[rec.terminal != 0]) == [TERMINAL_OUTSIDE] * m.episodes.count
    last = rec.state[-1]
    ws = m.workspace
    out = (last[:, 0] < ws.x[0]) | (last[:, 0] > ws.x[1]) | (last[:, 1] < ws.y[0])
    assert (out | (last[:, 1] > ws.y[1])).any()
    assert not kinds(rec, "land")


def test_geofence_lands(tmp_path):
    data = mission_data("connectivity")
    data["episodes"]["terminate_outside"] = False  # fly on past B, into the geofence
    m = make_mission(safety=NO_CHAIN, episodes=data["episodes"])
    result, rec, _ = fly(m, tmp_path, Straight(m))
    assert result.outcome == "aborted"
    assert set(kinds(rec, "land")) == {"geofence"}
    x, y = rec.state[-1, :, 0], rec.state[-1, :, 1]
    g = m.watchdog.geofence_margin_m
    out = (x < m.workspace.x[0] - g) | (x > m.workspace.x[1] + g)
    out |= (y < m.workspace.y[0] - g) | (y > m.workspace.y[1] + g)
    assert out.any()
    # The boundary constraint was violated before the geofence tripped.
    assert result.summary["violations"]["boundary"] > 0


def test_the_barrier_keeps_a_straight_flyer_inside(tmp_path):
    m = make_mission()  # the shipped chain: CBF-QP and shield
    result, rec, _ = fly(m, tmp_path, Straight(m))
    assert result.outcome == "completed"
    assert result.summary["violation_ticks"] == 0
    assert result.summary["interventions"]["cbf"] > 0


def test_link_loss_lands(tmp_path):
    m = make_mission(sim={"faults": {"agent": 0, "link_lost_at_s": 1.0}})
    result, rec, _ = fly(m, tmp_path)
    assert result.outcome == "aborted"
    assert "link_lost" in kinds(rec, "land")
    assert abs(rec.t_s[-1] - 1.0) < m.dt_s + 1e-9


def test_low_battery_lands(tmp_path):
    m = make_mission(sim={"faults": {"battery_start_v": 3.85, "battery_drain_v_per_s": 0.02}})
    result, rec, plant = fly(m, tmp_path)
    assert result.outcome == "aborted"
    assert kinds(rec, "land") == ["battery_low"] * 2  # both vehicles
    assert abs(rec.t_s[-1] - 2.5) < 2 * m.dt_s
    assert plant.phase is Phase.CLOSED and not plant._locked.any()  # landed, not cut


def test_critical_battery_stops_motors(tmp_path):
    m = make_mission(sim={"faults": {"battery_start_v": 3.65}})
    result, rec, plant = fly(m, tmp_path)
    assert result.outcome == "aborted"
    assert "battery_critical" in kinds(rec, "stop")
    assert plant._locked.all()  # the emergency stop was used
    assert [e["kind"] for e in rec.events][-1] == "stopped"


def test_locked_vehicle_stops():
    m = make_mission()
    h = Health.nominal(2, 4.0)
    h.locked[1] = True
    obs = Observation(0.0, m.starts, np.zeros(2), h)
    trips = Watchdog(m).check(obs, compute_s=0.0)
    assert [(t.kind, t.response, t.agent) for t in trips] == [("vehicle_locked", Response.STOP, 1)]


def test_nominal_tick_trips_nothing():
    m = make_mission()
    obs = Observation(0.0, m.starts, np.zeros(2), Health.nominal(2, 4.0))
    assert Watchdog(m).check(obs, compute_s=0.001) == []


def test_realtime_pacing_on_the_injected_clock(tmp_path):
    m = make_mission(sim={"mode": "realtime"}, episodes={"count": 1, "max_steps": 30})
    clock = ManualClock(50.0)
    result, rec, _ = fly(m, tmp_path, clock=clock, pacing="realtime")
    assert result.outcome == "completed"
    np.testing.assert_allclose(np.diff(rec.t_s), m.dt_s, atol=1e-9)
    assert result.summary["deadline_misses"] == 0


def test_aborted_flight_exits_4(tmp_path, capsys):
    data = mission_data()
    data["sim"] = {"faults": {"battery_start_v": 3.75}}
    import yaml

    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(data))
    code = main(["fly", str(path), "--runs-dir", str(tmp_path / "runs"), "--quiet"])
    out = capsys.readouterr().out
    assert code == 4
    assert "aborted" in out and "battery" in out


@pytest.mark.parametrize("name", ["connectivity"])
def test_shipped_mission_flies_clean_on_manual_clock(name, tmp_path):
    result, rec, _ = fly(make_mission(name), tmp_path)
    assert result.outcome == "completed" and result.summary["watchdog_trips"] == {}
    assert ROOT.exists()


def test_untrusted_estimate_holds():
    m = make_mission()
    h = Health.nominal(2, 4.0)
    h.estimate_ok[0] = False
    obs = Observation(0.0, m.starts, np.zeros(2), h)
    trips = Watchdog(m).check(obs, compute_s=0.0)
    assert [(t.kind, t.response, t.agent) for t in trips] == [("estimate_bad", Response.HOLD, 0)]


def reference_agent_trips(watchdog, obs):
    """The per-agent checks agent by agent, plainly (the loop the vectorised check replaced)."""
    lim, f, h, trips = watchdog.limits, watchdog._fence, obs.health, []
    for i in range(obs.state.shape[0]):
        if h.locked[i]:
            trips.append(("vehicle_locked", Response.STOP, i))
        if not h.estimate_ok[i]:
            trips.append(("estimate_bad", Response.HOLD, i))
        if not h.link_ok[i]:
            trips.append(("link_lost", Response.LAND, i))
        v = h.battery_v[i]
        if np.isfinite(v) and v < lim.battery_critical_v:
            trips.append(("battery_critical", Response.STOP, i))
        elif np.isfinite(v) and v < lim.battery_warn_v:
            trips.append(("battery_low", Response.LAND, i))
        age = obs.age_s[i]
        if age > lim.stale_land_s:
            trips.append(("stale_state", Response.LAND, i))
        elif age > lim.stale_hold_s:
            trips.append(("stale_state", Response.HOLD, i))
        x, y = obs.state[i, 0], obs.state[i, 1]
        if not (f[0] <= x <= f[1] and f[2] <= y <= f[3]):
            trips.append(("geofence", Response.LAND, i))
    return trips


def test_vectorised_agent_checks_match_the_plain_loop():
    m = make_mission()
    dog = Watchdog(m)
    lim = m.watchdog
    rng = np.random.default_rng(0)
    n, seen = 64, set()
    for _ in range(200):
        p = rng.random((6, n)) < 0.03  # a few agents with each fault
        h = Health(
            link_ok=~p[0],
            link_quality=np.ones(n),
            battery_v=np.where(
                p[1], rng.uniform(lim.battery_critical_v - 0.2, lim.battery_warn_v, n), 4.0
            ),
            estimate_ok=~p[2],
            locked=p[3],
        )
        h.battery_v[rng.random(n) < 0.02] = np.nan
        state = rng.uniform(-2.2, 2.2, (n, 3))
        state[rng.random(n) < 0.01, 0] = np.nan
        stamp = -np.where(p[4], rng.uniform(0.0, 2.0 * lim.stale_land_s, n), 0.0)
        obs = Observation(0.0, state, stamp, h)
        trips = [(t.kind, t.response, t.agent) for t in dog.check(obs, compute_s=0.0)]
        assert trips == reference_agent_trips(dog, obs)
        seen.update(kind for kind, _, _ in trips)
    assert len(seen) == 7  # every per-agent kind came up
