"""The Crazyflie backend flown through the real cflib against virtual Crazyflies on free UDP ports.

Nothing of ours stands in for cflib: every test connects cflib's ``udp://`` driver to
:mod:`drivers.vcf` vehicles (in this process, or the ``flightlab vcf`` command in another one).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from drivers import create_plant
from drivers.vcf import EXACT_TRACKING, SupervisorState, VcfFaults, VcfServer, vehicles_for
from flightlab import dynamics, errors
from flightlab.cli import main
from flightlab.mission import load_mission
from flightlab.plant import Phase, flight
from flightlab.records import load_records
from tests.conftest import ROOT, make_mission, mission_data
from tests.plant_contract import PlantContract

#: Crazyflie settings that keep the flights of these tests short (the firmware model is unchanged
#: apart from the vcf's landed hysteresis, shortened where a test says so).
FAST = {
    "takeoff_duration_s": 0.3,
    "land_duration_s": 0.3,
    "connect_timeout_s": 5.0,
}
#: Position tolerance between a crazyflie run on vcfs that track exactly (``EXACT_TRACKING``) and
#: the sim run of the same mission and seed, m: 95 % of a run's positions lie within
#: SIM_MATCH_P95_M of the sim's path (same agent, same episode), every one within SIM_MATCH_MAX_M.
#: Both integrate the same exact arcs; the real-time loop's tick jitter and the telemetry's age
#: (10 ms log period) shift *when* a vehicle gets somewhere, which compared step by step showed as
#: up to 5 cm on an idle machine (a time shift, not a different path).
SIM_MATCH_P95_M = 0.03
SIM_MATCH_MAX_M = 0.15
#: The vcf's default tracking model (the firmware's: 0.9 of a commanded velocity, with a lag)
#: against the sim. The firmware itself (SITL, measured 2026-12) flew the shipped missions'
#: episodes 13.5 % and 20 % longer than the sim, 5.0 and 6.1 cm p95 from the sim's path; these
#: bounds admit those figures with a margin, and reject exact tracking (length ratio 1.00).
FIRMWARE_LENGTH_RATIO = (1.05, 1.25)
FIRMWARE_P95_M = 0.08
FIRMWARE_MAX_M = 0.15


@pytest.fixture(autouse=True)
def _toc_cache_in_tmp(tmp_path, monkeypatch):
    # cflib's TOC cache goes under ~ by default; keep the tests' out of the home directory
    monkeypatch.setenv("HOME", str(tmp_path / "home"))


def start_vcf(mission, faults=None, fault_agent=None, **options):
    """An in-process vcf with one vehicle per agent, at the agents' starts."""
    vehicles = vehicles_for(
        mission.n_agents,
        [a.start for a in mission.agents],
        [a.name for a in mission.agents],
        faults,
        fault_agent,
        **options,
    )
    return VcfServer(vehicles).start()


def write_mission(tmp_path, name="connectivity", crazyflie=None, **changes):
    data = mission_data(name)
    data["crazyflie"] = {**FAST, "cache_dir": str(tmp_path / "toc"), **(crazyflie or {})}
    data.update(changes)
    path = tmp_path / f"{name}-cf.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def fly(path, tmp_path, uris, *extra, name="run"):
    run_dir = tmp_path / name
    argv = ["fly", str(path), "--backend", "crazyflie", "--uri", ",".join(uris)]
    code = main([*argv, "--run-dir", str(run_dir), "--quiet", "--skip-checklist", *extra])
    return code, run_dir


def fly_sim(path, tmp_path, *extra, name="sim"):
    run_dir = tmp_path / name
    assert main(["fly", str(path), "--run-dir", str(run_dir), "--quiet", *extra]) == 0
    return run_dir


def events(run_dir):
    return load_records(run_dir).events


def summary(run_dir):
    return json.loads((run_dir / "summary.json").read_text())


def distance_to_path(points, path):
    """Distance of each point ``(n, 2)`` to the polyline ``path`` ``(m, 2)``, m."""
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.einsum("nmk,mk->nm", points[:, None, :] - a[None], ab) / np.maximum(
        np.einsum("mk,mk->m", ab, ab), 1e-12
    )
    closest = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=-1).min(axis=1)


#: A tick this many periods after the one before it: the host stalled the real-time loop.
STALL_PERIODS = 3.0


def skip_if_the_host_stalled(records):
    """Parity needs a loop that held its period: a host too loaded to run it (a tick far later
    than the one before, while the vehicle flew on its last setpoint) skips the comparison,
    saying where, rather than failing it or passing it untested."""
    for ep in sorted(set(records.episode)):
        t = records.t_s[records.episode == ep]
        gaps = np.diff(t)
        if gaps.size > 2 and gaps.max() > STALL_PERIODS * np.median(gaps):
            k = int(gaps.argmax())
            pytest.skip(
                f"the host stalled the loop {gaps[k]:.2f} s at tick {k + 1} of episode {ep} "
                f"(period {np.median(gaps):.3f} s): too loaded for a real-time parity check"
            )


def compare_with_sim(cf_dir, sim_dir):
    """Each step's largest distance (over agents) from the sim's path, and the episodes' steps."""
    a, b = load_records(cf_dir), load_records(sim_dir)
    skip_if_the_host_stalled(a)
    diffs = []
    for ep in sorted(set(b.episode)):
        sa, sb = a.state[a.episode == ep], b.state[b.episode == ep]
        per_agent = [distance_to_path(sa[:, i, :2], sb[:, i, :2]) for i in range(sb.shape[1])]
        diffs.append(np.max(per_agent, axis=0))
    d = np.concatenate(diffs)
    return d, [e["steps"] for e in a.episodes], [e["steps"] for e in b.episodes]


def assert_matches_sim(d, scale=1.0):
    p95, worst = float(np.percentile(d, 95)), float(d.max())
    assert p95 < scale * SIM_MATCH_P95_M and worst < scale * SIM_MATCH_MAX_M, (p95, worst)
    return p95, worst


def on_floor_and_safe(server, k):
    snap = server.snapshot(k)
    return not snap["motors_running"] and snap["pose"][2] < 0.05


# -- the Plant contract -----------------------------------------------------------------------


class TestCrazyflieContract(PlantContract):
    @pytest.fixture(autouse=True)
    def _servers(self, tmp_path):
        self.tmp_path = tmp_path
        self.servers = []
        yield
        for s in self.servers:
            s.stop()

    def make_plant(self):
        mission = make_mission(crazyflie={**FAST, "cache_dir": str(self.tmp_path / "toc")})
        server = start_vcf(mission, landed_hysteresis_s=0.2)
        self.servers.append(server)
        return create_plant("crazyflie", mission, uris=server.uris), mission

    def advance(self, plant, dt_s):
        time.sleep(dt_s)

    def vehicles_safe(self, plant):
        server = self.servers[-1]
        deadline = time.monotonic() + 1.0  # a stopped vehicle falls for up to a third of a second
        while time.monotonic() < deadline:
            if all(on_floor_and_safe(server, k) for k in range(len(server.vehicles))):
                return True
            time.sleep(0.02)
        return False


def test_registry_imports_cflib_only_for_the_crazyflie_backend():
    code = (
        "import sys; from drivers import create_plant; from tests.conftest import make_mission; "
        "create_plant('sim', make_mission()); print('cflib' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.stdout.strip() == "False", out.stderr


def test_uris_come_from_the_mission_or_the_command_line(tmp_path):
    mission = load_mission(ROOT / "missions" / "obstacles.yaml")
    plant = create_plant("crazyflie", mission)
    assert [lk.uri for lk in plant.links] == [a.uri for a in mission.agents]
    with pytest.raises(errors.ConfigError, match="3 URI"):
        create_plant("crazyflie", mission, uris=["udp://a:1", "udp://a:2", "udp://a:3"])
    with pytest.raises(errors.ConfigError, match="share a URI"):
        create_plant("crazyflie", mission, uris=["udp://a:1", "udp://a:1"])
    with pytest.raises(errors.ConfigError, match="no uri"):
        create_plant("crazyflie", make_mission())  # connectivity.yaml has no URIs
    code = main(
        ["fly", str(ROOT / "missions" / "connectivity.yaml"), "--uri", "udp://a:1,udp://a:2"]
    )
    assert code == errors.EXIT_BAD_INPUT


def test_velocity_world_mapping_ends_on_the_unicycle_arc():
    from drivers.crazyflie import velocity_world_setpoint

    rng = np.random.default_rng(1)
    for _ in range(200):
        th, v, w, dt = rng.uniform(-np.pi, np.pi), rng.uniform(0, 0.5), rng.uniform(-2, 2), 0.05
        vx, vy = velocity_world_setpoint(v, w, th, dt)
        want = dynamics.step(np.array([0.0, 0.0, th]), np.array([v, w]), dt)
        np.testing.assert_allclose([vx * dt, vy * dt], want[:2], atol=1e-12)
    assert velocity_world_setpoint(0.3, 0.0, 0.0, 0.05) == (0.3, 0.0)


# -- end to end -------------------------------------------------------------------------------


def test_obstacles_end_to_end_flies_the_sims_flight_as_the_firmware_does(tmp_path):
    """``fly missions/obstacles.yaml --backend crazyflie`` on two vcfs with the firmware's tracking:
    the sim's flight within the firmware's bounds (FIRMWARE_*), with connect, arm, take-off, land
    and disarm seen on the vehicles."""
    mission_path = ROOT / "missions" / "obstacles.yaml"
    server = start_vcf(load_mission(mission_path))
    try:
        t0 = time.monotonic()
        code, run_dir = fly(mission_path, tmp_path, server.uris, "--episodes", "1")
        wall = time.monotonic() - t0
        snaps = [server.snapshot(k) for k in range(2)]
    finally:
        server.stop()
    assert code == errors.EXIT_OK, summary(run_dir)["reason"]
    s = summary(run_dir)
    assert s["backend"] == "crazyflie" and s["outcome"] == "completed" and s["success_rate"] == 1.0
    kinds = [e["kind"] for e in events(run_dir)]
    assert kinds[:2] == ["preflight", "takeoff"] and kinds[-1] == "landing", kinds
    for snap in snaps:  # flown, landed, disarmed by the plant, not locked
        assert snap["state"] is SupervisorState.PREFLIGHT and not snap["armed"]
        assert snap["pose"][2] < 0.05 and not snap["motors_running"]
        assert snap["battery_v"] < 4.15 and snap["params"]["stabilizer.estimator"] == 2
    sim_dir = fly_sim(mission_path, tmp_path, "--episodes", "1")
    d, cf_steps, sim_steps = compare_with_sim(run_dir, sim_dir)
    p95, worst = float(np.percentile(d, 95)), float(d.max())
    ratio = cf_steps[0] / sim_steps[0]
    print(
        f"obstacles, firmware tracking: wall {wall:.1f} s, steps {cf_steps} vs sim {sim_steps} "
        f"(ratio {ratio:.3f}), from the sim's path p95 {p95:.4f} m, max {worst:.4f} m"
    )
    lo, hi = FIRMWARE_LENGTH_RATIO
    assert lo <= ratio <= hi, ratio
    # the firmware's tracking is no disagreement with the commands to the estimate's checks
    assert not {"estimate_bad", "estimate_motion", "estimate_jump"} & set(s["watchdog_trips"])
    assert p95 < FIRMWARE_P95_M and worst < FIRMWARE_MAX_M, (p95, worst)
    rec = load_records(run_dir)
    age = rec.t_s[:, None] - rec.stamp
    assert np.all(age >= 0.0) and np.percentile(age, 99) < 0.1


@pytest.mark.parametrize("mode", ["hover", "velocity_world"])
def test_exact_tracking_flies_the_sims_flight(tmp_path, mode):
    """Vcfs that track exactly fly the sim's flight within SIM_MATCH_*: the timing and the
    setpoint mapping add nothing to the firmware's own tracking."""
    path = write_mission(
        tmp_path, crazyflie={"setpoint_mode": mode}, episodes={"count": 1, "max_steps": 40}
    )
    server = start_vcf(load_mission(path), landed_hysteresis_s=0.3, tracking=EXACT_TRACKING)
    try:
        code, run_dir = fly(path, tmp_path, server.uris)
        z = [server.snapshot(k)["pose"][2] for k in range(2)]
    finally:
        server.stop()
    assert code == errors.EXIT_OK, summary(run_dir)["reason"]
    d, cf_steps, sim_steps = compare_with_sim(run_dir, fly_sim(path, tmp_path))
    p95, worst = assert_matches_sim(d)
    print(f"{mode}: diff to sim p95 {p95:.4f} m, max {worst:.4f} m")
    assert cf_steps == sim_steps and max(z) < 0.05


def test_legacy_firmware_arms_and_stops_through_cflibs_fallbacks(tmp_path):
    mission = make_mission(crazyflie={**FAST, "cache_dir": str(tmp_path / "toc")})
    server = start_vcf(mission, protocol_version=11)
    try:
        plant = create_plant("crazyflie", mission, uris=server.uris)
        with pytest.warns(UserWarning, match="protocol version 12"):
            plant.connect()
            plant.arm()  # the platform port's arming request
            assert all(server.snapshot(k)["armed"] for k in range(2))
            plant.emergency_stop("test")  # the localization port's emergency stop
        plant.close()
        assert all(server.snapshot(k)["state"] is SupervisorState.LOCKED for k in range(2))
    finally:
        server.stop()


@pytest.mark.slow  # an optional knob, off by default; its firmware side is in test_vcf.py
def test_emergency_stop_keepalive_runs_from_arming_and_the_firmware_stops_after_it(tmp_path):
    crazyflie = {**FAST, "cache_dir": str(tmp_path / "toc"), "estop_watchdog": True}
    mission = make_mission(crazyflie=crazyflie)
    server = start_vcf(mission)
    try:
        plant = create_plant("crazyflie", mission, uris=server.uris)
        plant.connect()
        plant.arm()
        time.sleep(1.3)  # longer than the firmware's 1 s: the keepalives keep it armed
        assert all(server.snapshot(k)["state"] is SupervisorState.READY for k in range(2))
        plant.disarm()
        plant.close()
        time.sleep(1.2)  # no more keepalives: the firmware's watchdog locks it (documented)
        assert all(server.snapshot(k)["state"] is SupervisorState.LOCKED for k in range(2))
    finally:
        server.stop()


def test_link_latency_shows_in_the_state_age(tmp_path):
    mission = make_mission(crazyflie={**FAST, "cache_dir": str(tmp_path / "toc")})
    ages = {}
    for latency_s in (0.0, 0.04):
        server = start_vcf(mission, VcfFaults(latency_s=latency_s))
        try:
            plant = create_plant("crazyflie", mission, uris=server.uris)
            plant.connect()
            time.sleep(0.5)  # a few of cflib's pings for the round-trip time
            samples = []
            for _ in range(50):
                samples.append(plant.observe().age_s)
                time.sleep(0.01)
            plant.close()
        finally:
            server.stop()
        ages[latency_s] = float(np.median(samples))
    print(
        f"median state age: {ages[0.0] * 1e3:.1f} ms, with 40 ms latency {ages[0.04] * 1e3:.1f} ms"
    )
    # one way of latency (the telemetry's trip), mapped conservatively from the ping round trip
    assert ages[0.04] - ages[0.0] > 0.03


def test_vcf_command_serves_on_free_ports_and_stops_on_sigterm(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "flightlab.cli", "vcf", "--count", "2", "--port", "0"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        lines = [proc.stdout.readline() for _ in range(3)]
        assert lines[2].startswith("fly with: --uri "), lines
        uris = lines[2].split("--uri ")[1].strip().split(",")
        assert len(uris) == 2 and all(u.startswith("udp://127.0.0.1:") for u in uris)
        assert uris[0] != uris[1] and all(int(u.rsplit(":", 1)[1]) > 0 for u in uris)
        mission = make_mission(crazyflie={**FAST, "cache_dir": str(tmp_path / "toc")})
        plant = create_plant("crazyflie", mission, uris=uris)
        plant.connect()
        obs = plant.observe()
        plant.close()
        np.testing.assert_allclose(obs.state[:, :2], [[0.0, 0.0], [0.0, 0.5]], atol=1e-6)
        assert np.all(obs.health.link_ok) and np.all(obs.health.battery_v > 4.0)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err


# -- faults ------------------------------------------------------------------------------------


@pytest.mark.parametrize("fault", ["silent_at_s", "die_at_s"])
def test_a_vehicle_that_stops_answering_mid_flight_aborts_and_the_others_land(tmp_path, fault):
    path = write_mission(tmp_path)
    server = start_vcf(
        load_mission(path), VcfFaults(**{fault: 1.5}), fault_agent=0, landed_hysteresis_s=0.3
    )
    try:
        t0 = time.monotonic()
        code, run_dir = fly(path, tmp_path, server.uris)
        wall = time.monotonic() - t0
        other = server.snapshot(1)
        lost = server.snapshot(0)
    finally:
        server.stop()
    assert code == errors.EXIT_ABORTED
    s = summary(run_dir)
    assert s["outcome"] == "aborted" and "agent 0 link lost" in s["reason"]
    ev = events(run_dir)
    assert any(e["kind"] == "link_lost" and e["agent"] == 0 for e in ev)
    assert ev[-1]["kind"] == "landing"  # a graceful landing, not a stop
    rec = load_records(run_dir)  # records intact: every row readable, the episode closed
    assert rec.episodes[-1]["outcome"] == "aborted" and rec.terminal[-1] == 3
    assert len(rec.tick) == s["ticks"] > 10
    assert other["state"] is not SupervisorState.LOCKED and other["pose"][2] < 0.05
    assert not other["motors_running"]
    if fault == "silent_at_s":  # it still heard the landing
        assert lost["pose"][2] < 0.05 and lost["state"] is not SupervisorState.LOCKED
    else:
        assert lost["dead"] and not lost["motors_running"]
    print(f"{fault}: aborted after {wall:.1f} s wall")


def test_a_supervisor_lock_stops_every_vehicle(tmp_path):
    path = write_mission(tmp_path)
    server = start_vcf(load_mission(path), VcfFaults(lock_at_s=1.0), fault_agent=1)
    try:
        code, run_dir = fly(path, tmp_path, server.uris)
        snaps = [server.snapshot(k) for k in range(2)]
    finally:
        server.stop()
    assert code == errors.EXIT_ABORTED
    ev = events(run_dir)
    assert any(
        e["kind"] == "vehicle_locked" and e["agent"] == 1 and e["response"] == "stop" for e in ev
    )
    assert ev[-1]["kind"] == "stopped"
    for snap in snaps:  # the emergency stop locks both until a reboot
        assert snap["state"] is SupervisorState.LOCKED and not snap["motors_running"]


def test_a_low_battery_lands_gracefully(tmp_path):
    path = write_mission(tmp_path)
    faults = VcfFaults(battery_start_v=3.84, battery_drain_v_per_s=0.02)
    server = start_vcf(load_mission(path), faults, fault_agent=0, landed_hysteresis_s=0.3)
    try:
        code, run_dir = fly(path, tmp_path, server.uris)
        snaps = [server.snapshot(k) for k in range(2)]
    finally:
        server.stop()
    assert code == errors.EXIT_ABORTED
    ev = events(run_dir)
    trip = next(e for e in ev if e["kind"] == "battery_low")
    assert trip["agent"] == 0 and trip["response"] == "land"
    assert ev[-1]["kind"] == "landing"
    for snap in snaps:
        assert snap["state"] is not SupervisorState.LOCKED and snap["pose"][2] < 0.05
        assert not snap["armed"]


@pytest.mark.parametrize(
    ("faults", "match"),
    [
        (VcfFaults(battery_start_v=3.75), r"battery 3\.75 V is below 3\.80 V .* charge or swap"),
        (VcfFaults(lock_at_s=0.0), r"locked during take-off \(supervisor 0x.*locked.*reboot it"),
        (VcfFaults(no_positioning=True), r"estimate of cf2 .* did not settle within 0\.5 s"),
    ],
    ids=["flat battery", "locks on take-off", "no positioning"],
)
def test_preflight_and_take_off_failures_abort_with_the_reason(tmp_path, faults, match):
    cf = {**FAST, "cache_dir": str(tmp_path / "toc"), "estimate_timeout_s": 0.5}
    mission = make_mission(crazyflie=cf)
    server = start_vcf(mission, faults, fault_agent=1)
    try:
        plant = create_plant("crazyflie", mission, uris=server.uris)
        with pytest.raises(errors.PlantError, match=match):
            with flight(plant):
                pass
        assert plant.phase is Phase.CLOSED
        snaps = [server.snapshot(k) for k in range(2)]
        assert not any(s["motors_running"] for s in snaps)
        if "locked" not in match:  # refused before arming: nothing stopped, nothing locked
            assert all(s["state"] is SupervisorState.PREFLIGHT for s in snaps)
    finally:
        server.stop()


def test_ten_percent_packet_loss_still_flies_the_mission(tmp_path):
    path = write_mission(tmp_path, episodes={"count": 1, "max_steps": 40})
    server = start_vcf(
        load_mission(path),
        VcfFaults(loss=0.1, seed=3),
        landed_hysteresis_s=0.3,
        tracking=EXACT_TRACKING,
    )
    try:
        code, run_dir = fly(path, tmp_path, server.uris)
        snaps = [server.snapshot(k) for k in range(2)]
    finally:
        server.stop()
    assert code == errors.EXIT_OK, summary(run_dir)["reason"]
    # losing one packet in ten never starves the 10 ms telemetry for the 0.2 s of a stale hold;
    # a tick that ran long on this busy machine may warn (deadline_overrun) and nothing else
    assert set(summary(run_dir)["watchdog_trips"]) <= {"deadline_overrun"}
    sent = [s["packets_out"] for s in snaps]
    share = [s["dropped"] / s["streamed"] for s in snaps]
    assert all(0.07 < x < 0.13 for x in share), share  # the loss happened
    sim_dir = fly_sim(path, tmp_path)
    d, cf_steps, sim_steps = compare_with_sim(run_dir, sim_dir)
    p95, worst = assert_matches_sim(d, scale=2.0)
    print(f"10% loss: diff to sim p95 {p95:.4f} m, max {worst:.4f} m, sent {sent}, lost {share}")
    assert cf_steps == sim_steps == [40]


def _free_udp_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there any more
    return port


def test_connecting_where_nothing_listens_fails_fast_with_a_clear_error(tmp_path, capsys):
    path = write_mission(tmp_path, crazyflie={"connect_timeout_s": 2.0})
    uris = [f"udp://127.0.0.1:{_free_udp_port()}", f"udp://127.0.0.1:{_free_udp_port()}"]
    code, run_dir = fly(path, tmp_path, uris)
    assert code == errors.EXIT_ABORTED
    reason, wall = summary(run_dir)["reason"], summary(run_dir)["wall_s"]
    assert "\n" not in reason and uris[0] in reason and "connection refused" in reason
    assert f"reason: {reason}" in capsys.readouterr().out
    assert wall < 2.0  # refused at once, well before the connect timeout
    print(f"nothing listens: {wall:.2f} s: {reason}")


def test_a_peer_that_never_replies_times_out_with_a_clear_error(tmp_path, capsys):
    path = write_mission(tmp_path, crazyflie={"connect_timeout_s": 1.0})
    server = start_vcf(load_mission(path), VcfFaults(mute=True), fault_agent=1)
    try:
        code, run_dir = fly(path, tmp_path, server.uris)
    finally:
        server.stop()
    assert code == errors.EXIT_ABORTED
    reason, wall = summary(run_dir)["reason"], summary(run_dir)["wall_s"]
    assert "\n" not in reason and server.uris[1] in reason and "no reply within 1 s" in reason
    assert server.uris[0] not in reason  # the one that answered is not blamed
    # the timeout, then closing the links: cflib's teardown of a silent one takes up to ~2 s
    assert 1.0 <= wall < 1.0 + 4.0
    print(f"silent peer: {wall:.2f} s: {reason}")


def test_sigint_twice_stops_the_motors(tmp_path):
    """The first Ctrl-C lands; a second one during the landing stops the motors at once."""
    path = write_mission(tmp_path, crazyflie={"land_duration_s": 3.0})
    server = start_vcf(load_mission(path))
    env = {**os.environ, "HOME": str(tmp_path / "home")}
    argv = [sys.executable, "-m", "flightlab.cli", "fly", str(path), "--backend", "crazyflie"]
    argv += ["--uri", ",".join(server.uris), "--run-dir", str(tmp_path / "run"), "--quiet"]
    argv += ["--skip-checklist"]
    try:
        proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 30
        while server.snapshot(0)["state"] is not SupervisorState.FLYING:
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.05)
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)  # land
        while server.snapshot(0)["pose"][2] > 0.45:  # the landing has begun
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.02)
        proc.send_signal(signal.SIGINT)  # stop now
        proc.communicate(timeout=20)
        snaps = [server.snapshot(k) for k in range(2)]
    finally:
        server.stop()
    assert proc.returncode == errors.EXIT_INTERRUPTED
    for snap in snaps:
        assert snap["state"] is SupervisorState.LOCKED and not snap["motors_running"]


def fly_as_a_service(tmp_path, server, path):
    """``flightlab fly --backend crazyflie`` as a service manager starts it (own process group,
    no terminal), once vehicle 0 is flying."""
    argv = [sys.executable, "-m", "flightlab.cli", "fly", str(path), "--backend", "crazyflie"]
    argv += ["--uri", ",".join(server.uris), "--run-dir", str(tmp_path / "run"), "--quiet"]
    argv += ["--skip-checklist"]
    env = {**os.environ, "HOME": str(tmp_path / "home")}
    proc = subprocess.Popen(
        argv,
        cwd=ROOT,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    deadline = time.monotonic() + 30
    while server.snapshot(0)["state"] is not SupervisorState.FLYING:
        assert time.monotonic() < deadline and proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    return proc, deadline


@pytest.mark.parametrize("twice", [False, True], ids=["once", "twice"])
def test_sigterm_lands_every_vehicle_and_a_second_one_stops_the_motors(tmp_path, twice):
    """The first SIGTERM lands and disarms every vehicle; a second one during the landing stops
    the motors at once, as a second Ctrl-C does."""
    path = write_mission(tmp_path, crazyflie={"land_duration_s": 3.0 if twice else 1.0})
    server = start_vcf(load_mission(path))
    proc = None
    try:
        proc, deadline = fly_as_a_service(tmp_path, server, path)
        time.sleep(1.0)
        os.killpg(proc.pid, signal.SIGTERM)  # land
        if twice:
            while server.snapshot(0)["pose"][2] > 0.45:  # the landing has begun
                assert time.monotonic() < deadline and proc.poll() is None
                time.sleep(0.02)
            os.killpg(proc.pid, signal.SIGTERM)  # stop now
        _, err = proc.communicate(timeout=20)
        snaps = [server.snapshot(k) for k in range(2)]
    finally:
        if proc is not None and proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        server.stop()
    assert proc.returncode == errors.EXIT_SIGTERM, err
    for snap in snaps:
        assert not snap["motors_running"]
        if twice:
            assert snap["state"] is SupervisorState.LOCKED
        else:  # landed and disarmed, not dropped: no lock, on the floor
            assert snap["state"] is not SupervisorState.LOCKED
            assert snap["pose"][2] < 0.05 and not snap["armed"]
    s = summary(tmp_path / "run")
    assert s["outcome"] == "interrupted" and "SIGTERM" in s["reason"]
    if not twice:
        assert [e["kind"] for e in events(tmp_path / "run")][-1] == "landing"
