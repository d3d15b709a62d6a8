"""What the real firmware does that the Crazyflie backend must survive: a vehicle clock that runs
at its own rate, tracking that is not the sim's, and an estimator that resets itself in flight.

The pieces are tested alone on given times (the timestamp map, the estimate's checks, the
watchdog's escalation, the vcf's tracking); the flights are the real cflib against virtual
Crazyflies with the matching fault knobs.
"""

from __future__ import annotations

import math
import re
import time

import numpy as np
import pytest

from drivers.cf_integrity import EstimateIntegrity, IntegrityLimits, limits_for
from drivers.cf_timing import MIN_SPAN_S, LogClock
from drivers.vcf import EXACT_TRACKING, VcfFaults, VcfTracking, VirtualCrazyflie
from flightlab import errors
from flightlab.mission import load_mission
from flightlab.plant import Health, Observation
from flightlab.records import load_records
from flightlab.settings.plant import CrazyflieConfig
from safety.watchdog import Response, Watchdog
from tests.conftest import make_mission
from tests.helpers import recompute
from tests.test_crazyflie import (
    events,
    fly,
    skip_if_the_host_stalled,
    start_vcf,
    summary,
    write_mission,
)
from tests.test_vcf import Drive, hover


@pytest.fixture(autouse=True)
def _toc_cache_in_tmp(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))  # cflib's TOC cache, off the home dir


# -- the timestamp map --------------------------------------------------------------------------


def feed_clock(rate, seconds, seed=0, period_s=0.01, rtt_s=0.0):
    """A vehicle clock at ``rate`` stamping a sample every ``period_s`` of host time for
    ``seconds``, each arriving after 0.3 ms plus exponential jitter (mean 2 ms); returns the map,
    each sample's mapped age at arrival and its error against the true measurement time, s."""
    rng = np.random.default_rng(seed)
    clock, last = LogClock(), -math.inf
    ages, errors_s = [], []
    host0, boot = 5000.0, 12.0  # the vehicle booted 12 s of its own time before
    for k in range(int(round(seconds / period_s))):
        t = host0 + k * period_s
        ms = int(round((boot + (t - host0) * rate) * 1000.0)) & 0xFFFFFF
        rx = t + 0.0003 + rng.exponential(0.002)
        stamp = clock.stamp(ms, rx, last, rtt_s)
        last = rx
        ages.append(rx - stamp)
        errors_s.append(stamp - t)
    return clock, np.array(ages), np.array(errors_s)


@pytest.mark.parametrize("rate", [1.0, 0.983, 1.03])
def test_the_timestamp_map_follows_a_drifting_clock_for_50_s(rate):
    """The measured case: a clock 1.7 % slow aged the state from 0.04 to 0.91 s in 50 s under an
    offset-only map. Fitted offset and rate keep every age within the link's own delays."""
    clock, ages, err = feed_clock(rate, 50.0)
    assert clock.confident
    assert clock.rate == pytest.approx(rate, rel=1e-4)
    assert ages.min() >= 0.0 and ages.max() < 0.03  # jitter up to ~20 ms, never a drift
    late = err[len(err) // 2 :]
    # conservative (a stamp a little after the measurement: the least delay, ~0.3 ms) and tight
    assert late.min() > -0.002 and late.max() < 0.002
    assert np.median(ages[-500:]) - np.median(ages[:500]) < 0.002  # no growth


def test_before_the_rate_is_known_a_slow_clock_still_ages_nothing():
    clock, ages, _ = feed_clock(0.983, 1.5)
    assert not clock.confident  # not judged before MIN_SPAN_S of samples
    assert ages.max() < 0.03
    clock, _, _ = feed_clock(0.983, MIN_SPAN_S + 0.5)
    assert clock.confident


def test_the_rate_stays_within_its_bounds_and_the_counter_wrap_is_followed():
    clock, ages, _ = feed_clock(0.5, 5.0)  # beyond RATE_BOUND: held at the bound, and it shows
    assert clock.rate == pytest.approx(0.8)
    wrap = LogClock()
    last = -math.inf
    for k in range(400):  # across the 24-bit counter's wrap
        ms = ((1 << 24) - 2000 + 10 * k) & 0xFFFFFF
        rx = 100.0 + 0.01 * k + 0.001
        stamp = wrap.stamp(ms, rx, last, 0.0)
        last = rx
        assert rx - 0.002 <= stamp <= rx
    assert wrap.wraps_ms == 1 << 24


# -- the estimate's checks ----------------------------------------------------------------------

LIMITS = IntegrityLimits(max_speed_m_s=0.75, max_climb_m_s=2.5)


def fly_straight(mon, t0, t1, v=0.3, drift_m_s=0.0, x0=0.0, yaw=0.0, period_s=0.01, cmd_s=0.05):
    """Samples of a vehicle flying at ``v`` along ``yaw`` from ``x0`` (its estimate drifting by
    ``drift_m_s`` along +y), commanded every ``cmd_s``; returns the last x."""
    x = x0
    t = t0
    next_cmd = t0
    while t < t1 - 1e-9:
        if t >= next_cmd - 1e-9:
            mon.command(t, v, 0.0)
            next_cmd += cmd_s
        mon.sample(t, x * math.cos(yaw), x * math.sin(yaw) + drift_m_s * (t - t0), 0.5, yaw)
        x += v * period_s
        t = round(t + period_s, 9)
    return x


def test_limits_come_from_the_fastest_command_and_high_level_move():
    cfg = CrazyflieConfig(transit_speed_m_s=0.3, takeoff_duration_s=2.0, land_duration_s=1.0)
    lim = limits_for(0.5, cfg)
    assert lim.max_speed_m_s == pytest.approx(1.5 * 0.5)  # the action bound beats 1.5 x 0.3
    assert lim.max_climb_m_s == pytest.approx(1.5 * 1.5 * 0.5 / 1.0)  # the landing's peak
    assert limits_for(0.2, cfg).max_speed_m_s == pytest.approx(1.5 * 1.5 * 0.3)


def test_a_jump_no_vehicle_can_make_is_untrusted_until_the_estimate_is_back():
    mon = EstimateIntegrity("cf1 (udp://x)", 0, LIMITS)
    fly_straight(mon, 0.0, 1.0, v=0.5)  # 0.5 m/s: within the 0.75 m/s bound
    ok, reports = mon.status(1.0)
    assert ok and reports == []
    mon.sample(1.0, 1.4, 0.3, 0.0, 0.0)  # from (0.5, 0, 0.5): 0.95 m sideways, 0.5 m down
    ok, reports = mon.status(1.01)
    assert not ok and [r.kind for r in reports] == ["estimate_jump"]
    assert "cf1 (udp://x)" in reports[0].message and "jumped 0.95 m sideways" in reports[0].message
    assert reports[0].response == "warn" and mon.jumps == 1
    mon.sample(1.5, 1.4, 0.3, 0.5, 0.0)  # still off: untrusted, reported once
    assert mon.status(1.5) == (False, [])
    mon.sample(1.6, 0.52, 0.0, 0.5, 0.0)  # back where it was trusted
    assert mon.status(1.6) == (True, [])


def test_a_jump_toward_a_fresh_external_pose_is_a_correction_and_stays_trusted():
    """After 0.8 s without poses an estimate drifting 0.4 m/s (0.32 m) is pulled back toward
    the pose just sent, all the way or half of it (an estimator's gain): it fused it (counted,
    no report). The same step with no pose sent, onto a pose 0.3 s old, or away from the pose
    is a jump."""
    outcomes = {}
    cases = {  # (the pose's time, its y), the estimate's y after the step
        "onto": ((1.805, 0.0), 0.0),
        "half way": ((1.805, 0.0), 0.16),
        "no pose": (None, 0.0),
        "stale pose": ((1.5, 0.0), 0.0),
        "away": ((1.805, 0.0), 0.48),
    }
    for case, (ref, y_after) in cases.items():
        mon = EstimateIntegrity("cf1", 0, LIMITS)
        fly_straight(mon, 0.0, 1.0, v=0.0)
        for k in range(81):  # 0.8 s drifting along +y, no pose sent
            mon.sample(1.0 + 0.01 * k, 0.0, 0.4 * 0.01 * k, 0.5, 0.0)
        if ref is not None:
            mon.reference(ref[0], 0.0, ref[1], 0.5)
        mon.sample(1.81, 0.0, y_after, 0.5, 0.0)  # 0.16-0.32 m in 10 ms: the bound is 0.11 m
        ok, reports = mon.status(1.81)
        outcomes[case] = (ok, [r.kind for r in reports], mon.jumps, mon.corrections)
    assert outcomes["onto"] == outcomes["half way"] == (True, [], 0, 1)
    for case in ("no pose", "stale pose", "away"):
        assert outcomes[case] == (False, ["estimate_jump"], 1, 0), case


def test_an_untrusted_estimate_on_a_fresh_external_pose_is_trusted_again():
    mon = EstimateIntegrity("cf1", 0, LIMITS)
    fly_straight(mon, 0.0, 1.0, v=0.0)
    mon.sample(1.0, 2.0, 0.0, 0.5, 0.0)  # a reset: 2 m away, nothing sent there
    assert not mon.status(1.0)[0]
    mon.reference(1.5, 1.0, 0.0, 0.5)  # mocap says the vehicle is at x = 1 m
    mon.sample(1.6, 2.0, 0.0, 0.5, 0.0)  # still on the reset's estimate: 1 m off the pose
    assert not mon.status(1.6)[0]
    mon.sample(1.65, 1.05, 0.0, 0.5, 0.0)  # fused: on the pose, far from the last trusted (0, 0)
    assert mon.status(1.65) == (True, [])
    mon.sample(2.5, 3.0, 0.0, 0.5, 0.0)  # the pose is 1 s old now: a jump again
    assert not mon.status(2.5)[0] and mon.jumps == 2


def test_a_small_step_and_a_fast_fall_are_no_jump():
    mon = EstimateIntegrity("cf1", 0, LIMITS)
    mon.sample(0.0, 0.0, 0.0, 0.5, 0.0)
    mon.sample(0.01, 0.08, 0.0, 0.5, 0.0)  # 8 cm (a fused pose pulls it): within the slack
    mon.sample(0.02, 0.08, 0.0, 0.46, 0.0)  # falling at 4 m/s
    assert mon.status(0.02) == (True, [])


def test_an_estimate_that_drifts_against_the_commands_is_untrusted_while_it_does():
    mon = EstimateIntegrity("cf2", 1, LIMITS)
    x = fly_straight(mon, 0.0, 3.0, v=0.3)  # follows its commands: fine
    assert mon.status(3.0) == (True, [])
    fly_straight(mon, 3.0, 6.0, v=0.3, drift_m_s=0.3, x0=x)  # drifts sideways at 0.3 m/s
    ok, reports = mon.status(6.0)
    assert not ok and [r.kind for r in reports] == ["estimate_motion"]
    assert "cf2" in reports[0].message and mon.disagreements == 1
    mon.stop_commands()  # a high-level move follows: nothing to compare with
    assert mon.status(6.0) == (True, [])


def test_the_firmwares_tracking_is_not_a_disagreement():
    """A vcf with the firmware's tracking (0.9 of the command, lagging) turning at full rate: its
    estimate's motion is within the check's allowance."""
    mon = EstimateIntegrity("cf1", 0, LIMITS)
    d = Drive()
    d.airborne()
    rng = np.random.default_rng(2)
    for _ in range(120):  # 6 s of random commands at 20 Hz, full speed and yaw rate included
        v, w = float(rng.choice([0.0, 0.5])), float(rng.uniform(-1.5, 1.5))
        mon.command(d.t, v, w)
        d.send(hover(v, 0.0, math.degrees(w), 0.5))
        for _ in range(5):
            d.to(round(d.t + 0.01, 9))
            x, y, z, yaw = d.v.estimate_pose
            mon.sample(d.t, x, y, z, yaw)
        assert mon.status(d.t) == (True, []), d.t
    mon_frozen = EstimateIntegrity("cf1", 0, LIMITS)
    for k in range(300):  # the same commands' kind to an estimate that never moves
        mon_frozen.command(0.01 * k, 0.5, 0.0)
        mon_frozen.sample(0.01 * k, 0.0, 0.0, 0.5, 0.0)
    assert not mon_frozen.status(3.0)[0]


# -- the watchdog's answer ----------------------------------------------------------------------


def test_an_untrusted_estimate_holds_then_lands_after_estimate_land_s():
    m = make_mission(watchdog={"estimate_land_s": 0.5})
    dog = Watchdog(m)

    def trips(t_s, trusted):
        h = Health.nominal(2, 4.0)
        h.estimate_ok[:] = trusted
        obs = Observation(t_s, m.starts, np.full(2, t_s), h)
        return [(t.kind, t.response, t.agent) for t in dog.check(obs, compute_s=0.0)]

    assert trips(0.0, [True, True]) == []
    assert trips(0.05, [False, True]) == [("estimate_bad", Response.HOLD, 0)]
    assert trips(0.50, [False, True]) == [("estimate_bad", Response.HOLD, 0)]
    assert trips(0.55, [False, True]) == [("estimate_bad", Response.LAND, 0)]
    assert trips(0.60, [True, True]) == []  # trusted again: the count starts afresh
    assert trips(0.65, [False, True]) == [("estimate_bad", Response.HOLD, 0)]
    dog.reset()
    assert trips(1.5, [False, True]) == [("estimate_bad", Response.HOLD, 0)]


# -- the vcf's tracking -------------------------------------------------------------------------


def test_the_vcf_reaches_nine_tenths_of_a_commanded_velocity_with_a_lag():
    d = Drive()
    d.airborne()
    x0 = d.v.pose[0]
    d.send(hover(0.3, 0.0, 0.0, 0.5))
    tau = VcfTracking().velocity_tau_s
    d.to(d.t + tau)
    assert d.v.velocity[0] == pytest.approx(0.27 * (1.0 - math.exp(-1.0)), rel=1e-6)
    for _ in range(20):  # 2 s of fresh setpoints: steady at 0.27 m/s
        d.send(hover(0.3, 0.0, 0.0, 0.5))
        d.to(round(d.t + 0.1, 9))
    assert d.v.velocity[0] == pytest.approx(0.27, rel=1e-4)
    t_flown = 2.0 + tau
    want = 0.27 * (t_flown - tau * (1.0 - math.exp(-t_flown / tau)))  # the lag's exact integral
    assert d.v.pose[0] - x0 == pytest.approx(want, rel=1e-6)


def test_the_vcfs_turning_flight_is_the_lags_exact_solution():
    """Against a fine Euler integration of v' = (g R(yaw) v_cmd - v) / tau, yaw' = omega."""
    d = Drive(start=(0.0, 0.0, 0.3))
    d.airborne()
    x, y, _, yaw = d.v.pose
    vel = complex(*d.v.velocity)
    g, tau, h = 0.9, 0.2, 1e-5
    for v_cmd, w in [(0.5, 1.2), (0.2, -1.5), (0.0, 0.4)]:
        d.send(hover(v_cmd, 0.0, math.degrees(w), 0.5))
        w = math.radians(float(np.float32(math.degrees(w))))  # as the packet carries it
        for _ in range(int(0.3 / h)):
            target = g * float(np.float32(v_cmd)) * complex(math.cos(yaw), math.sin(yaw))
            vel += h * (target - vel) / tau
            x, y, yaw = x + h * vel.real, y + h * vel.imag, yaw + h * w
        d.to(round(d.t + 0.3, 9))
    got = d.v.pose
    assert got[0] == pytest.approx(x, abs=2e-5) and got[1] == pytest.approx(y, abs=2e-5)


def test_the_height_follows_the_setpoint_with_its_own_lag_and_flies_on_the_estimate():
    d = Drive()
    d.airborne(height=0.5)
    d.send(hover(0.0, 0.0, 0.0, 0.8))
    d.to(d.t + 0.15)
    assert d.v.pose[2] == pytest.approx(0.8 - 0.3 * math.exp(-1.0), rel=1e-6)
    exact = Drive(tracking=VcfTracking(height_tau_s=0.0))
    exact.airborne(height=0.5)
    exact.send(hover(0.0, 0.0, 0.0, 0.8))
    exact.to(exact.t + 0.01)
    assert exact.v.pose[2] == pytest.approx(0.8)


def test_an_estimator_reset_jumps_the_estimate_and_the_vehicle_flies_on_it():
    v = VirtualCrazyflie("t", start=(1.0, 2.0, 0.0), faults=VcfFaults(estimator_reset_at_s=1.5))
    d = Drive(v)
    d.airborne(height=0.5)  # flying since about 0.02 s
    for _ in range(8):
        d.send(hover(0.0, 0.0, 0.0, 0.5))
        d.to(round(d.t + 0.1, 9))
    assert v.estimator_fault_s is not None and not v.info_bitfield & (1 << 5)  # not tumbled
    assert v.estimate_pose[:2] == pytest.approx((0.0, 0.0), abs=1e-9)  # kalman.initialX/Y
    for _ in range(10):
        d.send(hover(0.0, 0.0, 0.0, 0.5))
        d.to(round(d.t + 0.1, 9))
    # it holds its estimate at 0.5 m, which read 0 m when it was truly at 0.5 m: it climbed
    assert v.estimate_pose[2] == pytest.approx(0.5, abs=1e-3)
    assert v.pose[2] == pytest.approx(1.0, abs=1e-3)
    assert v.pose[:2] == pytest.approx((1.0, 2.0), abs=1e-9)


def test_the_clock_rate_knob_stamps_the_log_packets():
    v = VirtualCrazyflie("t", faults=VcfFaults(clock_rate=0.983))
    v.reboot(10.0)
    assert v.clock_ms(10.0) == 0 and v.clock_ms(60.0) == round(50_000 * 0.983)
    with pytest.raises(ValueError, match="clock_rate"):
        VcfFaults(clock_rate=3.0)
    assert EXACT_TRACKING.velocity_gain == 1.0 and EXACT_TRACKING.velocity_tau_s == 0.0


# -- flights through cflib ----------------------------------------------------------------------


def test_a_vehicle_clock_1_7_percent_slow_flies_the_mission_without_a_stale_hold(tmp_path):
    path = write_mission(tmp_path, episodes={"count": 1, "max_steps": 300})
    mission = load_mission(path)
    server = start_vcf(mission, VcfFaults(clock_rate=0.983), landed_hysteresis_s=0.2)
    try:
        code, run_dir = fly(path, tmp_path, server.uris)
    finally:
        server.stop()
    s = summary(run_dir)
    rec = load_records(run_dir)
    skip_if_the_host_stalled(rec)  # a stalled loop ages every state, whatever the map
    assert code == errors.EXIT_OK, s["reason"]
    assert s["outcome"] == "completed" and s["success_rate"] == 1.0
    assert "stale_state" not in s["watchdog_trips"] and s["watchdog_holds"] == 0
    age = rec.t_s[:, None] - rec.stamp
    flown_s = rec.t_s[-1] - rec.t_s[0]
    # an offset-only map would have aged the state by 17 ms per second flown
    assert flown_s > 5.0 and age.max() < 0.05 and np.percentile(age, 99) < 0.03
    for name, c in s["plant"]["clock"].items():
        assert c["fitted"] and c["span_s"] > 5.0
        assert c["rate"] == pytest.approx(0.983, rel=1e-3), name
    print(
        f"clock 0.983: {flown_s:.1f} s flown, age p50 {np.median(age) * 1e3:.1f} ms, max "
        f"{age.max() * 1e3:.1f} ms, rates {[c['rate'] for c in s['plant']['clock'].values()]}"
    )


def test_a_vehicle_clock_outside_the_tolerance_lands_naming_the_vehicle(tmp_path):
    path = write_mission(tmp_path, episodes={"count": 1, "max_steps": 200})
    server = start_vcf(
        load_mission(path), VcfFaults(clock_rate=0.9), fault_agent=1, landed_hysteresis_s=0.2
    )
    try:
        code, run_dir = fly(path, tmp_path, server.uris)
    finally:
        server.stop()
    assert code == errors.EXIT_ABORTED
    ev = [e for e in events(run_dir) if e["kind"] == "clock_rate"]
    assert len(ev) == 1 and ev[0]["agent"] == 1 and ev[0]["response"] == "land"
    assert server.uris[1] in ev[0]["message"] and "cf2" in ev[0]["message"]
    # The fitted rate, from timestamps that jitter with the host's load: 10 % slow, to 0.5 %.
    slow = re.search(r"runs (\d+\.\d) % slow", ev[0]["message"])
    assert slow and abs(float(slow.group(1)) - 10.0) <= 0.5, ev[0]["message"]
    s = summary(run_dir)
    assert "stale_state" not in s["watchdog_trips"]  # the map follows it: flagged, not held
    assert events(run_dir)[-1]["kind"] == "landing"


def test_an_estimator_reset_in_flight_holds_lands_and_is_not_counted_as_a_collision(tmp_path):
    """The measured case: the Kalman filter reset itself after a flip (no tumble reported), the
    estimate jumped by metres, and the plant recorded a collision that did not happen, then
    "confirmed" a landing 1.3 m up. Here agent 0's estimate jumps onto agent 1 (its
    ``kalman.initialX/Y`` are set there), 0.5 m down."""
    path = write_mission(
        tmp_path,
        crazyflie={"params": [["kalman.initialX", -1.45], ["kalman.initialY", -0.35]]},
        episodes={"count": 1, "max_steps": 300},
        watchdog={"estimate_land_s": 0.5},
    )
    faults = VcfFaults(estimator_reset_at_s=1.0)
    server = start_vcf(load_mission(path), faults, fault_agent=0, landed_hysteresis_s=0.2)
    try:
        t0 = time.monotonic()
        code, run_dir = fly(path, tmp_path, server.uris)
        wall = time.monotonic() - t0
        time.sleep(0.4)  # a fall from 0.5 m takes 0.32 s
        snaps = [server.snapshot(k) for k in range(2)]
        reset_s = server.vehicles[0].estimator_fault_s
    finally:
        server.stop()
    assert code == errors.EXIT_ABORTED and reset_s is not None
    ev = events(run_dir)
    kinds = [(e["kind"], e["response"], e["agent"]) for e in ev]
    jump = [e for e in ev if e["kind"] == "estimate_jump"]
    assert len(jump) == 1 and jump[0]["agent"] == 0 and server.uris[0] in jump[0]["message"]
    bad = [k for k in kinds if k[0] == "estimate_bad"]
    assert bad[0] == ("estimate_bad", "hold", 0) and bad[-1] == ("estimate_bad", "land", 0)
    holds = [e["t_s"] for e in ev if e["kind"] == "estimate_bad"]
    assert holds[-1] - holds[0] == pytest.approx(0.5, abs=0.15)
    s = summary(run_dir)
    # the phantom collision is recorded as untrusted, never as a violation
    assert s["violations"]["collision"] == 0 and s["untrusted_violations"]["collision"] > 0
    assert s["untrusted_ticks"] >= s["untrusted_violations"]["collision"]
    rec = load_records(run_dir)
    assert not rec.estimate_ok[:, 0].all() and rec.estimate_ok[:, 1].all()
    figures = recompute(load_records(run_dir).meta["mission"], rec)
    assert figures["violations"] == s["violations"]
    assert figures["untrusted_violations"] == s["untrusted_violations"]
    # the landing: agent 0's estimate reads the floor while it is not there, so it is not
    # taken as confirmed; agent 1 lands as usual
    assert "cf1" in s["reason"] and "landing not confirmed" in s["reason"]
    assert "estimate untrusted for" in s["reason"]  # the watchdog's landing comes first
    assert not any(e["kind"] == "landing" for e in ev) and ev[-1]["kind"] == "abort"
    for snap in snaps:
        assert not snap["motors_running"] and snap["pose"][2] < 0.05
    assert snaps[1]["state"].name == "PREFLIGHT" and not snaps[1]["armed"]  # landed, disarmed
    print(f"estimator reset: aborted after {wall:.1f} s wall; {s['reason']}")


def test_an_estimate_drifting_against_the_commands_holds_and_lands(tmp_path):
    """A vehicle whose estimate runs off at 0.5 m/s along +x in flight (no positioning deck): its
    estimate no longer follows the commands; the landing, whose height is fine, is confirmed."""
    path = write_mission(
        tmp_path, episodes={"count": 1, "max_steps": 300}, watchdog={"estimate_land_s": 0.5}
    )
    faults = VcfFaults(estimate_drift_m_s=0.5)
    server = start_vcf(load_mission(path), faults, fault_agent=0, landed_hysteresis_s=0.2)
    try:
        code, run_dir = fly(path, tmp_path, server.uris)
        snaps = [server.snapshot(k) for k in range(2)]
    finally:
        server.stop()
    assert code == errors.EXIT_ABORTED
    ev = events(run_dir)
    motion = [e for e in ev if e["kind"] == "estimate_motion"]
    assert motion and motion[0]["agent"] == 0 and server.uris[0] in motion[0]["message"]
    assert not any(e["kind"] == "estimate_jump" for e in ev)  # no single step is a jump
    bad = [(e["response"], e["agent"]) for e in ev if e["kind"] == "estimate_bad"]
    assert bad[0] == ("hold", 0) and bad[-1] == ("land", 0)
    assert ev[-1]["kind"] == "landing"
    for snap in snaps:
        assert snap["state"].name == "PREFLIGHT" and snap["pose"][2] < 0.05
    print(f"estimate drift: {motion[0]['message']}")
