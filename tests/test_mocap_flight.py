"""Flights on mocap over zenoh through the real cflib and virtual Crazyflies: the end-to-end
path in three processes, and the faults (publisher killed, rate drop, jump, swapped bodies,
payloads of the wrong version or length). Real zenoh sessions on free loopback ports."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from drivers import mocap_publish as mp
from drivers.vcf import SupervisorState
from flightlab import errors
from flightlab.cli import main
from flightlab.mission import load_mission
from flightlab.records import load_records
from tests.conftest import ROOT
from tests.test_crazyflie import (
    assert_matches_sim,
    compare_with_sim,
    fly_sim,
    on_floor_and_safe,
    start_vcf,
    write_mission,
)
from tests.test_mocap import free_endpoint

PY = sys.executable
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


@pytest.fixture(autouse=True)
def _toc_cache_in_tmp(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))


def events(run_dir):
    return load_records(run_dir).events


def summary(run_dir):
    return json.loads((run_dir / "summary.json").read_text())


class World:
    """In-process virtual Crazyflies, their truth on zenoh, and a mocap publisher thread."""

    def __init__(self, path, faults=None, rate_hz=100.0, vcf_options=None):
        self.mission = load_mission(path)
        names = [a.name for a in self.mission.agents]
        self.server = start_vcf(self.mission, landed_hysteresis_s=0.3, **(vcf_options or {}))
        self.truth_ep, self.mocap_ep = free_endpoint(), free_endpoint()
        self.truth = mp.TruthPublisher(self.server, names, [self.truth_ep]).start()
        self.stop_ev = threading.Event()
        self.thread = None
        if faults is not None:
            self.pub = mp.PosePublisher(self.mission.mocap, names, listen=[self.mocap_ep])
            self.pub.open()
            self.reader = mp.VcfTruth(names, [self.truth_ep])
            args = (self.pub, self.reader, rate_hz, self.stop_ev, faults)
            self.thread = threading.Thread(target=mp.stream, args=args, daemon=True)
            self.thread.start()

    def close(self):
        self.stop_ev.set()
        if self.thread is not None:
            self.thread.join(timeout=3.0)
            self.reader.close()
            self.pub.close()
        self.truth.stop()
        self.server.stop()

    def snap(self, k):
        return self.server.snapshot(k)


def fly_mocap(path, tmp_path, world, *extra, name="run"):
    run_dir = tmp_path / name
    argv = ["fly", str(path), "--backend", "crazyflie", "--uri", ",".join(world.server.uris)]
    argv += ["--mocap", f"zenoh:{world.mocap_ep}", "--run-dir", str(run_dir), "--quiet"]
    argv += ["--skip-checklist"]
    return main([*argv, "--rerun", "off", *extra]), run_dir


def short_mission(tmp_path, steps=60, **mocap):
    return write_mission(tmp_path, episodes={"count": 1, "max_steps": steps}, mocap=mocap)


def landed_safely(world):
    for k in range(len(world.server.vehicles)):
        s = world.snap(k)
        assert s["state"] is not SupervisorState.LOCKED, s["state"]
        assert on_floor_and_safe(world.server, k), s


# -- the end-to-end path, in three processes ----------------------------------------------------
def _wait_line(proc, needle, timeout_s=30.0):
    deadline = time.monotonic() + timeout_s
    lines = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if needle in line:
            return line, lines
    raise AssertionError(f"no {needle!r} from {proc.args}: {lines}")


@pytest.mark.slow
def test_three_processes_fly_the_obstacles_mission_on_mocap_and_match_the_sim(tmp_path):
    """vcf (with its truth on zenoh) | mocap publisher | flightlab fly: the vehicles, whose own
    estimates drift in flight, receive and fuse the external poses (the vcf says how many, and
    that the estimates stayed on the truth), and the flight matches --backend sim at the
    Crazyflie bounds (the vcfs track exactly)."""
    path = write_mission(tmp_path, "obstacles", episodes={"count": 1, "max_steps": 400})
    truth, mocap = free_endpoint(), free_endpoint()
    cli = [PY, "-m", "flightlab.cli"]
    vcf = subprocess.Popen(
        [*cli, "vcf", "--mission", str(path), "--truth", f"zenoh:{truth}",
         "--estimate-drift", "0.2", "--exact-tracking"],
        stdout=subprocess.PIPE, text=True, env=ENV,
    )  # fmt: skip
    vcf_out = ""
    pub = None
    try:
        uris = _wait_line(vcf, "fly with: --uri")[0].split("--uri", 1)[1].strip()
        pub = subprocess.Popen(
            [*cli, "mocap", "publish", "--from", "vcf", str(path), "--truth", f"zenoh:{truth}",
             "--listen", f"zenoh:{mocap}", "--rate", "100"],
            stdout=subprocess.PIPE, text=True, env=ENV,
        )  # fmt: skip
        _wait_line(pub, "publishing")
        run_dir = tmp_path / "run"
        fly = subprocess.run(
            [*cli, "fly", str(path), "--backend", "crazyflie", "--uri", uris, "--mocap",
             f"zenoh:{mocap}", "--run-dir", str(run_dir), "--quiet", "--rerun", "off",
             "--skip-checklist"],
            capture_output=True, text=True, env={**ENV, "HOME": str(tmp_path / "home")},
            timeout=120,
        )  # fmt: skip
        assert fly.returncode == 0, fly.stderr + fly.stdout
    finally:
        for p in (pub, vcf):
            if p is not None:
                p.send_signal(signal.SIGTERM)
                out, _ = p.communicate(timeout=10)
                vcf_out = out if p is vcf else vcf_out
    s = summary(run_dir)
    assert s["outcome"] == "completed" and s["success_rate"] == 1.0
    # the vcf process: every vehicle fused the poses at about the mocap rate, and its estimate,
    # which drifts 0.2 m/s in flight (2 m over this flight), ended on the truth
    wall = s["wall_s"]
    for name in ("cf1", "cf2"):
        line = next(x for x in vcf_out.splitlines() if x.startswith(f"{name}: "))
        fused = int(line.split()[1])
        err_m = float(line.split("estimate ")[1].split()[0])
        assert fused > 50 * wall and err_m < 0.06 and 0.2 * wall > 1.0, (line, wall)
    for body, c in s["plant"]["mocap"].items():
        assert c["forwarded"] > 50 * wall and c["dropped"] == {}, (body, c)
    d, cf_steps, sim_steps = compare_with_sim(run_dir, fly_sim(path, tmp_path))
    p95, worst = assert_matches_sim(d)
    print(f"mocap e2e: steps {cf_steps} vs sim {sim_steps}, p95 {p95:.4f} m, max {worst:.4f} m")
    assert abs(cf_steps[0] - sim_steps[0]) <= max(2, 0.03 * sim_steps[0])
    rec = load_records(run_dir)
    age = rec.t_s[:, None] - rec.stamp
    assert np.all(age >= 0.0) and np.percentile(age, 99) < 0.1


def test_external_poses_arrive_and_correct_a_drifting_estimator(tmp_path):
    """With an on-board estimate drifting at 0.2 m/s in flight, the forwarded poses keep it on
    the truth."""
    path = short_mission(tmp_path)
    # the same flight carries payloads of the wrong length (one flight fewer for the suite)
    world = World(path, mp.PublishFaults(bad_at_s=0.5, bad_kind="length", bad_every=5))
    for v in world.server.vehicles:
        v.faults.estimate_drift_m_s = 0.2
    try:
        code, run_dir = fly_mocap(path, tmp_path, world)
        bad_sent = list(world.pub.bad_sent)
        snaps = [world.snap(k) for k in range(2)]
        used = [s["ext_poses_used"] for s in snaps]
        err = [np.hypot(*np.subtract(s["estimate"], s["pose"][:2])) for s in snaps]
        time.sleep(0.5)
        idle = [world.snap(k)["ext_poses_used"] for k in range(2)]
    finally:
        world.close()
    assert code == errors.EXIT_OK, summary(run_dir)["reason"]
    s = summary(run_dir)
    assert s["outcome"] == "completed"
    wall = s["wall_s"]
    assert all(u > 50 * wall for u in used), (used, wall)  # ~100 Hz for the whole flight
    # 0.2 m/s x the flight's wall time uncorrected; corrected, what drifted since the last pose
    # (the flight's close stops the forwarding a few hundredths of a second before the snapshot)
    assert all(e < 0.06 for e in err) and 0.2 * wall > 0.5, (err, wall)
    assert idle == used or all(i >= u for i, u in zip(idle, used))
    snap_pose = snaps[0]["ext_pose"]
    assert np.isfinite(snap_pose).all() and abs(np.linalg.norm(snap_pose[3:]) - 1.0) < 1e-5
    assert_wrong_payloads_dropped_counted_reported_once(run_dir, "length", bad_sent)


def test_a_gap_in_the_poses_holds_and_the_estimate_pulled_back_onto_them_is_trusted(tmp_path):
    """0.8 s without poses while the estimates drift 0.4 m/s: the states age into a HOLD, and
    when the poses return each estimator is pulled back onto them faster than a vehicle flies.
    That is a correction (counted), not an estimator reset: the flight completes."""
    path = short_mission(tmp_path, steps=80, low_rate_grace_s=3.0)  # the rate counts the gap
    world = World(path, mp.PublishFaults(gap_at_s=0.5, gap_s=0.8))
    for v in world.server.vehicles:
        v.faults.estimate_drift_m_s = 0.4
    try:
        code, run_dir = fly_mocap(path, tmp_path, world)
        landed_safely(world)
    finally:
        world.close()
    s = summary(run_dir)
    assert code == errors.EXIT_OK, s["reason"]
    assert s["outcome"] == "completed" and s["watchdog_trips"].get("stale_state", 0) >= 1
    for name, counts in s["plant"]["estimate"].items():
        assert counts["corrections"] >= 1 and counts["jumps"] == 0, (name, counts)


# -- the rehearsal: --backend sim --mocap zenoh ------------------------------------------------
def test_the_sim_rehearsal_is_fed_from_zenoh_and_flies_the_sims_flight(tmp_path):
    """The sim's truth out over zenoh and back: two episodes of the obstacles mission's first 45
    steps as plain --backend sim flies them, at the Crazyflie parity bounds (the reset between
    them is no jump), each observation a pose that came over zenoh (its age is the pose's, not
    zero; the poses were counted per body)."""
    path = write_mission(tmp_path, "obstacles", episodes={"count": 2, "max_steps": 45})
    run_dir = tmp_path / "rehearsal"
    argv = ["fly", str(path), "--backend", "sim", "--mocap", f"zenoh:{free_endpoint()}"]
    code = main([*argv, "--run-dir", str(run_dir), "--quiet", "--rerun", "off"])
    assert code == errors.EXIT_OK, summary(run_dir)["reason"]
    s = summary(run_dir)
    assert s["backend"] == "sim" and s["outcome"] == "completed"
    sim_dir = fly_sim(path, tmp_path)
    d, steps, sim_steps = compare_with_sim(run_dir, sim_dir)
    p95, worst = assert_matches_sim(d)
    assert steps == sim_steps == [45, 45] and s["watchdog_trips"] == {}
    # fed from zenoh: every body's poses counted at about the mocap rate, none dropped
    wall = s["wall_s"]
    for body in ("cf1", "cf2"):
        c = s["plant"]["mocap"][body]
        assert c["dropped"] == {} and c["used"] > 70 * wall, (c, wall)
        assert c["published"] >= c["received"]
    assert summary(sim_dir)["plant"] == {}
    rec, plain = load_records(run_dir), load_records(sim_dir)
    age = rec.t_s[:, None] - rec.stamp
    print(f"rehearsal: p95 {p95:.4f} m, max {worst:.4f} m, age p99 {np.percentile(age, 99):.4f} s")
    assert np.all(age > 0.0) and np.percentile(age, 99) < 0.03, age  # a 100 Hz stream's age
    assert np.all(plain.t_s[:, None] - plain.stamp == 0.0)


# -- faults -------------------------------------------------------------------------------------
def test_publisher_killed_mid_flight_holds_then_lands_within_the_limits(tmp_path):
    path = short_mission(tmp_path, steps=200)
    world = World(path)  # no publisher thread: the publisher is a process of its own
    pub = subprocess.Popen(
        [PY, "-m", "flightlab.cli", "mocap", "publish", "--from", "vcf", str(path), "--truth",
         f"zenoh:{world.truth_ep}", "--listen", f"zenoh:{world.mocap_ep}"],
        stdout=subprocess.PIPE, text=True, env=ENV,
    )  # fmt: skip
    killed = {}

    def kill_after_take_off():
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and world.snap(0)["pose"][2] < 0.4:
            time.sleep(0.02)
        time.sleep(1.0)
        pub.send_signal(signal.SIGKILL)
        killed["t"] = time.monotonic()

    try:
        _wait_line(pub, "publishing")
        killer = threading.Thread(target=kill_after_take_off, daemon=True)
        killer.start()
        code, run_dir = fly_mocap(path, tmp_path, world)
        killer.join(timeout=5)
        landed_safely(world)
    finally:
        pub.kill()
        pub.wait(timeout=5)
        world.close()
    assert code == errors.EXIT_ABORTED
    s = summary(run_dir)
    lim = load_mission(path).watchdog
    assert "stale" in s["reason"] or "old" in s["reason"], s["reason"]
    ev = events(run_dir)
    stale = [e for e in ev if e["kind"] == "stale_state"]
    holds = [e for e in stale if e["response"] == "hold"]
    lands = [e for e in stale if e["response"] == "land"]
    assert holds and lands and holds[0]["t_s"] < lands[0]["t_s"]
    assert {e["agent"] for e in lands} <= {0, 1}
    # HOLD from stale_hold_s after the last pose, LAND at stale_land_s (a tick of slack each)
    # the plant clock is this process's monotonic clock, as the kill's time is
    hold_after_kill = holds[0]["t_s"] - killed["t"]
    assert lim.stale_hold_s - 0.02 <= hold_after_kill <= lim.stale_hold_s + 0.15, hold_after_kill
    span = lands[0]["t_s"] - holds[0]["t_s"]
    assert span == pytest.approx(lim.stale_land_s - lim.stale_hold_s, abs=0.15), span
    assert ev[-1]["kind"] == "landing"
    rec = load_records(run_dir)  # records intact
    assert rec.episodes[-1]["outcome"] == "aborted" and len(rec.tick) == s["ticks"] > 10


def test_rate_dropping_to_30_hz_warns_then_lands(tmp_path):
    path = short_mission(tmp_path, steps=200, low_rate_grace_s=0.5, low_rate_response="land")
    world = World(path, mp.PublishFaults(slow_at_s=1.5, slow_rate_hz=30.0))
    try:
        code, run_dir = fly_mocap(path, tmp_path, world)
        landed_safely(world)
    finally:
        world.close()
    assert code == errors.EXIT_ABORTED
    ev = [e for e in events(run_dir) if e["kind"] == "mocap_rate"]
    warns = [e for e in ev if e["response"] == "warn"]
    lands = [e for e in ev if e["response"] == "land"]
    assert warns and lands and warns[0]["t_s"] < lands[0]["t_s"]
    assert lands[0]["t_s"] - warns[0]["t_s"] == pytest.approx(0.5, abs=0.2)
    assert "outside 80-120 Hz" in warns[0]["message"]
    assert summary(run_dir)["outcome"] == "aborted"


def test_a_1_m_jump_holds_and_then_lands(tmp_path):
    path = short_mission(tmp_path, steps=200, jump_land_s=1.0)
    world = World(path, mp.PublishFaults(jump_at_s=1.5, jump_m=1.0, jump_body=1))
    try:
        code, run_dir = fly_mocap(path, tmp_path, world)
        landed_safely(world)
        err = np.hypot(*np.subtract(world.snap(1)["estimate"], world.snap(1)["pose"][:2]))
    finally:
        world.close()
    assert code == errors.EXIT_ABORTED
    ev = events(run_dir)
    jump = [e for e in ev if e["kind"] == "mocap_jump"]
    bad = [e for e in ev if e["kind"] == "estimate_bad"]
    assert (
        jump[0]["response"] == "warn"
        and jump[0]["agent"] == 1
        and "jumped 1.0" in jump[0]["message"]
    )
    assert bad and all(e["agent"] == 1 and e["response"] == "hold" for e in bad)
    assert jump[-1]["response"] == "land"
    assert jump[-1]["t_s"] - jump[0]["t_s"] == pytest.approx(1.0, abs=0.2)
    assert err < 0.05  # the jumped poses were not forwarded: its estimator was not dragged off


def test_two_bodies_swapped_before_take_off_refuse_naming_both(tmp_path, capsys):
    path = short_mission(tmp_path)
    world = World(path, mp.PublishFaults(swap=(0, 1)))
    try:
        code, run_dir = fly_mocap(path, tmp_path, world)
        snaps = [world.snap(k) for k in range(2)]
    finally:
        world.close()
    assert code == errors.EXIT_ABORTED
    reason = summary(run_dir)["reason"]
    assert "take-off refused" in reason and "bodies cf1 and cf2 look swapped" in reason, reason
    for snap in snaps:  # never took off, never got a (wrong) external pose
        assert snap["pose"][2] == 0.0 and snap["ext_poses_used"] == 0
        assert snap["state"] is not SupervisorState.LOCKED


def test_wrong_payloads_are_dropped_and_reported_once(tmp_path):
    """Payloads of another version mid-flight (the wrong length: the drifting-estimator flight
    above)."""
    path = short_mission(tmp_path)
    world = World(path, mp.PublishFaults(bad_at_s=0.5, bad_kind="version", bad_every=5))
    try:
        code, run_dir = fly_mocap(path, tmp_path, world)
        bad_sent = list(world.pub.bad_sent)  # some after the flight's session closed
    finally:
        world.close()
    assert code == errors.EXIT_OK, summary(run_dir)["reason"]
    assert_wrong_payloads_dropped_counted_reported_once(run_dir, "version", bad_sent)


def assert_wrong_payloads_dropped_counted_reported_once(run_dir, kind, bad_sent):
    ev = [e for e in events(run_dir) if e["kind"] == "mocap_payload"]
    assert sorted(e["agent"] for e in ev) == [0, 1], ev  # once per body
    assert all(e["response"] == "warn" and "dropped" in e["message"] for e in ev)
    assert ("payload version 2" if kind == "version" else "47 bytes") in ev[0]["message"]
    # counted per body and kind, in summary.json and in the records alike
    counts = summary(run_dir)["plant"]["mocap"]
    assert counts == load_records(run_dir).meta["plant"]["mocap"]
    for body, sent in zip(("cf1", "cf2"), bad_sent):
        dropped = counts[body]["dropped"]
        assert set(dropped) == {kind} and sent / 2 <= dropped[kind] <= sent, (dropped, sent)
        assert counts[body]["used"] > 100 and counts[body]["forwarded"] > 100
