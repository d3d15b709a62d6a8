"""Mocap over zenoh, without flying: the payload, the health monitor on an injected clock, the
mission section, the source and publisher on real loopback sessions, and the CLI's errors."""

from __future__ import annotations

import json
import math
import os
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import yaml

from drivers.mocap import MocapSource, agreement_problem
from drivers.mocap_health import BodyHealth
from drivers.mocap_payload import SIZE, PayloadError, Pose, decode, encode, quat_of_yaw, yaw_of
from drivers.mocap_publish import PosePublisher, PublishFaults, bad_payload, stream
from flightlab import errors
from flightlab.cli import main
from flightlab.errors import ConfigError, PlantError
from flightlab.records import load_records
from flightlab.settings.mocap import Mocap
from tests.conftest import ROOT, make_mission
from tests.test_crazyflie import distance_to_path
from tests.test_hostile_input import assert_bad_input


def free_endpoint():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


# -- the payload --------------------------------------------------------------------------------
def test_payload_round_trips_and_has_the_documented_layout():
    pose = Pose(7, 1.7e9 + 0.123456, (0.5, -1.25, 0.75), quat_of_yaw(0.3), 0.875, True)
    raw = encode(pose)
    assert len(raw) == SIZE == 48
    back = decode(raw)
    assert back.frame == 7 and back.valid and back.quality == 0.875
    assert back.t_s == pytest.approx(pose.t_s, abs=1e-6)
    np.testing.assert_allclose(back.position, pose.position, atol=1e-6)
    assert back.yaw_rad == pytest.approx(0.3, abs=1e-6)
    # the table of docs/mocap.md, field by field, as another language would write it
    v, flags, reserved, frame, t_us = struct.unpack_from("<BBHIQ", raw, 0)
    assert (v, flags, reserved, frame, t_us) == (1, 1, 0, 7, round(pose.t_s * 1e6))
    assert struct.unpack_from("<3f", raw, 16) == pytest.approx(pose.position)
    assert struct.unpack_from("<4f", raw, 28) == pytest.approx(pose.quat)
    assert struct.unpack_from("<f", raw, 44)[0] == 0.875
    assert not decode(encode(Pose(1, 0.0, (0, 0, 0), valid=False))).valid


@pytest.mark.parametrize("yaw", [-3.0, -1.0, 0.0, 0.5, 3.1])
def test_yaw_of_the_quaternion_of_a_yaw(yaw):
    assert yaw_of(quat_of_yaw(yaw)) == pytest.approx(yaw)


def test_wrong_version_or_length_is_not_a_pose():
    good = encode(Pose(1, 1.0, (0.0, 0.0, 0.0)))
    with pytest.raises(PayloadError, match="version 2") as e:
        decode(bad_payload("version", good))
    assert e.value.kind == "version"
    for raw in (good[:-1], good + b"\0", b""):
        with pytest.raises(PayloadError, match="bytes") as e:
            decode(raw)
        assert e.value.kind == "length"


# -- the health monitor, on an injected clock ---------------------------------------------------
def feed_stream(mon, t0, t1, rate_hz, x=lambda t: 0.0):
    t = t0
    while t < t1 - 1e-9:
        mon.feed(Pose(0, 1000.0 + t, (x(t), 0.0, 0.5)), rx_s=t)
        t += 1.0 / rate_hz


def ticks(mon, t0, t1, rate_hz, tick_s=0.1):
    """Feed ``rate_hz`` poses tick by tick, the status after each: ``[(now, report), ...]``."""
    found = []
    for k in range(round((t1 - t0) / tick_s)):
        a = t0 + k * tick_s
        n0, n1 = math.ceil(a * rate_hz - 1e-9), math.ceil((a + tick_s) * rate_hz - 1e-9)
        for j in range(n0, n1):
            mon.feed(Pose(0, 1000.0 + j / rate_hz, (0.0, 0.0, 0.5)), rx_s=j / rate_hz)
        found += [(a + tick_s, r) for r in mon.status(a + tick_s)[1]]
    return found


def test_rate_in_band_says_nothing_and_a_drop_to_30_hz_warns_once_then_lands():
    cfg = Mocap(low_rate_grace_s=1.0, low_rate_response="land")
    mon = BodyHealth("cf1", 0, cfg)
    feed_stream(mon, 0.0, 2.0, 100.0)
    hz, jitter = mon.rate(2.0)
    assert hz == pytest.approx(100.0, abs=1.0) and jitter < 1e-6
    assert mon.status(2.0) == (True, [])
    found = ticks(mon, 2.0, 5.0, 30.0)
    warns = [(t, r) for t, r in found if r.response == "warn"]
    lands = [(t, r) for t, r in found if r.response == "land"]
    assert len(warns) == 1 and "outside 80-120 Hz" in warns[0][1].message
    assert lands and all(r.kind == "mocap_rate" and r.agent == 0 for _, r in lands)
    assert "at 30 Hz" in lands[-1][1].message
    # warned as soon as the 1 s window dips under 80 Hz; land low_rate_grace_s later
    assert warns[0][0] < 2.5 and lands[0][0] - warns[0][0] == pytest.approx(1.0, abs=0.11)


def test_a_high_rate_warns_and_warn_response_never_escalates():
    mon = BodyHealth("cf1", 0, Mocap(low_rate_response="warn", low_rate_grace_s=0.0))
    found = ticks(mon, 0.0, 2.0, 200.0)
    assert [r.response for _, r in found] == ["warn"] and "200 Hz" in found[0][1].message
    found = ticks(mon, 2.0, 5.0, 20.0)
    assert [r.response for _, r in found] == ["warn"] and "20 Hz" in found[0][1].message


def test_a_1_m_jump_is_untrusted_until_back_and_lands_after_jump_land_s():
    cfg = Mocap(max_speed_m_s=2.0, jump_slack_m=0.05, jump_land_s=2.0)
    mon = BodyHealth("cf2", 1, cfg)
    feed_stream(mon, 0.0, 1.0, 100.0, x=lambda t: 0.3 * t)  # 0.3 m/s: no jump
    assert mon.status(1.0) == (True, [])
    feed_stream(mon, 1.0, 1.5, 100.0, x=lambda t: 0.3 + 1.0)  # 1 m away, and it stays there
    ok, reports = mon.status(1.5)
    assert not ok and not mon.trusted
    assert [r.kind for r in reports] == ["mocap_jump"] and "jumped 1.0" in reports[0].message
    feed_stream(mon, 1.5, 3.01, 100.0, x=lambda t: 0.3 + 1.0)
    assert mon.status(2.9) == (False, [])
    ok, reports = mon.status(3.01)
    assert not ok and [(r.kind, r.response) for r in reports] == [("mocap_jump", "land")]
    feed_stream(mon, 3.01, 3.2, 100.0, x=lambda t: 0.31)  # back where it was trusted
    assert mon.status(3.2) == (True, [])


def test_after_a_rebase_poses_measured_before_it_are_not_used_and_no_jump_is_seen():
    mon = BodyHealth("cf1", 0, Mocap())
    feed_stream(mon, 0.0, 0.5, 100.0, x=lambda t: 1.0)  # where the vehicle was
    mon.rebase(since_t_s=1000.5)  # moved to x = 0 on purpose at 1000.5 (Unix s)
    assert not mon.feed(Pose(0, 1000.499, (1.0, 0.0, 0.5)), rx_s=0.501)  # still in flight
    feed_stream(mon, 0.5, 1.0, 100.0, x=lambda t: 0.0)
    assert mon.last.position[0] == 0.0 and mon.status(1.0) == (True, [])


def test_invalid_and_low_quality_poses_are_not_used():
    mon = BodyHealth("cf1", 0, Mocap(min_quality=0.5))
    assert not mon.feed(Pose(0, 1.0, (0, 0, 0), valid=False), 0.0)
    assert not mon.feed(Pose(0, 1.0, (0, 0, 0), quality=0.4), 0.0)
    assert mon.feed(Pose(0, 1.0, (0, 0, 0), quality=0.6), 0.0)
    assert not mon.feed(Pose(0, 0.5, (0, 0, 0)), 0.01)  # older than the last one
    assert (mon.received, mon.used, mon.invalid) == (4, 1, 2)


def test_bad_payloads_are_counted_and_reported_once_per_kind():
    mon = BodyHealth("cf1", 0, Mocap())
    for _ in range(3):
        mon.bad_payload("version", "payload version 2, this reader knows version 1")
    mon.bad_payload("length", "payload of 47 bytes, version 1 has 48")
    _, reports = mon.status(0.0)
    assert [r.kind for r in reports] == ["mocap_payload"] * 2
    assert mon.dropped == {"version": 3, "length": 1}
    mon.bad_payload("version", "again")
    assert mon.status(0.1) == (True, [])


def test_agreement_names_both_bodies_of_a_swap():
    own = np.array([[0.0, 0.4], [0.0, -0.4]])
    assert agreement_problem(["cf1", "cf2"], own + 0.01, own, 0.15) == ""
    msg = agreement_problem(["cf1", "cf2"], own[::-1], own, 0.15)
    assert "bodies cf1 and cf2 look swapped" in msg
    msg = agreement_problem(["cf1", "cf2"], own + [[2.0, 0.0], [0.0, 0.0]], own, 0.15)
    assert "cf1 is 2.00 m from its vehicle's own estimate" in msg


# -- the mission section ------------------------------------------------------------------------
@pytest.mark.parametrize(
    "section, match",
    [
        ({"key": "mocap/pose"}, r"mocap.key: .* must contain '\{body\}'"),
        ({"key": "mocap/*/{body}"}, "no wildcards"),
        ({"bodies": ["a"]}, r"mocap.bodies: 1 rigid bod\(ies\) for 2 agent"),
        ({"bodies": ["a", "a"]}, "share a rigid body"),
        ({"bodies": ["a/b", "c"]}, r"mocap.bodies\[0\]"),
        ({"connect": ["tcp/localhost"]}, r"mocap.connect\[0\]: .* not a zenoh endpoint"),
        ({"rate_warn_hz": [120, 80]}, "mocap.rate_warn_hz"),
        ({"low_rate_response": "panic"}, "mocap.low_rate_response"),
        ({"rate": 100}, "mocap.rate: unknown key"),
    ],
)
def test_bad_mocap_sections_name_the_field(section, match):
    with pytest.raises(ConfigError, match=match):
        make_mission(mocap=section)


def test_bodies_default_to_the_agents_names():
    m = make_mission(mocap={"key": "vicon/{body}"})
    assert m.mocap.body_names(tuple(a.name for a in m.agents)) == ("cf1", "cf2")
    assert m.mocap.key_of("cf1") == "vicon/cf1"


# -- source and publisher on real loopback sessions ---------------------------------------------
@pytest.fixture
def link():
    """A publisher listening on a free loopback port and a source connected to it."""
    ep = free_endpoint()
    cfg = Mocap()
    pub = PosePublisher(cfg, ["cf1", "cf2"], listen=[ep])
    pub.open()
    src = MocapSource(cfg, ["cf1", "cf2"], connect=[ep])
    src.open()
    deadline = time.monotonic() + 5.0
    while not pub.matched() and time.monotonic() < deadline:
        time.sleep(0.01)
    yield pub, src
    src.stop()
    pub.close()


def test_poses_arrive_with_their_own_age_and_bad_payloads_are_dropped_counted_reported_once(link):
    pub, src = link
    poses = np.array([[0.1, 0.2, 0.5, 0.3], [1.0, -1.0, 0.5, -0.2]])
    deadline = time.monotonic() + 5.0
    while not np.all(np.isfinite(src.latest()[1])):  # a put before the route is up is lost
        assert time.monotonic() < deadline
        pub.publish(poses, time.time() - 0.05)  # measured 50 ms ago
        time.sleep(0.02)
    t = time.time() - 0.05
    good = encode(Pose(1, t, (0.0, 0.0, 0.0)))
    for _ in range(5):
        pub.put(0, bad_payload("version", good))
    for _ in range(3):
        pub.put(1, bad_payload("length", good))
    src.wait_for_poses()
    deadline = time.monotonic() + 2.0
    while sum(h.dropped.get("version", 0) + h.dropped.get("length", 0) for h in src.health) < 8:
        assert time.monotonic() < deadline, [h.dropped for h in src.health]
        time.sleep(0.01)
    state, stamp = src.latest()
    np.testing.assert_allclose(state, [[0.1, 0.2, 0.3], [1.0, -1.0, -0.2]], atol=1e-6)
    age = src.clock.now() - stamp
    assert np.all(age >= 0.05) and np.all(age < 1.0), age
    assert [h.dropped for h in src.health] == [{"version": 5}, {"length": 3}]
    ok, reports = src.status(src.clock.now())
    assert ok.all() and [(r.kind, r.agent) for r in reports] == [
        ("mocap_payload", 0),
        ("mocap_payload", 1),
    ]
    assert src.status(src.clock.now())[1] == ()  # once


def test_stream_publishes_at_the_rate_and_slows_down_on_the_fault(link):
    pub, src = link

    class Still:
        finished = False

        def poses(self):
            return np.array([[0.0, 0.0, math.nan, 0.0], [1.0, 0.0, math.nan, 0.0]]), time.time()

        def close(self):
            pass

    stop = threading.Event()
    faults = PublishFaults(slow_at_s=0.6, slow_rate_hz=30.0)
    frames = stream(pub, Still(), 100.0, stop, faults, duration_s=1.2)
    assert 60 + 15 <= frames <= 60 + 20 + 5, frames
    assert src.health[0].used == pytest.approx(frames, abs=3)


def test_a_silent_body_fails_the_wait_naming_it():
    src = MocapSource(Mocap(first_pose_timeout_s=0.3), ["cf1", "cf9"], connect=[free_endpoint()])
    src.open()
    try:
        with pytest.raises(PlantError, match="no mocap pose for body cf1, cf9 within 0.3 s"):
            src.wait_for_poses()
    finally:
        src.stop()


# -- the command line ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "argv, match",
    [
        (["fly", "missions/connectivity.yaml", "--mocap", "vicon"], "--mocap: 'vicon'"),
        (["fly", "missions/connectivity.yaml", "--mocap", "zenoh:tcp/x"], "not a zenoh endpoint"),
        (["mocap", "publish", "--from", "sim"], "give --from sim MISSION"),
        (
            ["mocap", "publish", "--from", "sim", "missions/connectivity.yaml", "--swap", "cf1"],
            "--swap: name two different bodies",
        ),
    ],
)
def test_bad_mocap_flags_get_one_line_and_exit_2(argv, match, capsys, tmp_path):
    argv = [*argv, "--runs-dir", str(tmp_path)] if argv[0] == "fly" else argv
    assert main(argv) == errors.EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err


# -- flightlab mocap publish, as a process ------------------------------------------------------
class Collector:
    """Every payload on ``mocap/*/pose`` at ``endpoint``: ``(key, rx_s, raw)`` (a callback
    subscriber, undeclared by :meth:`close`)."""

    def __init__(self, endpoint, key="mocap/*/pose"):
        from drivers.zenoh_session import open_session

        self.got = []
        self.lock = threading.Lock()
        self.session = open_session("peer", [endpoint], ())
        self.sub = self.session.declare_subscriber(key, self._on)

    def _on(self, sample):
        with self.lock:
            self.got.append((str(sample.key_expr), time.monotonic(), sample.payload.to_bytes()))

    def close(self):
        self.sub.undeclare()
        self.session.close()

    def poses(self, key):
        with self.lock:
            return [(t, decode(raw)) for k, t, raw in self.got if k == key]


def publish(*args):
    cmd = [sys.executable, "-m", "flightlab.cli", "mocap", "publish", *map(str, args)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def collect(proc, ep, timeout_s=60.0):
    """Subscribe at ``ep`` while ``proc`` publishes; its output, and what arrived."""
    col = Collector(ep)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    finally:
        col.close()
    assert proc.returncode == 0, err
    return out, col


def rate_of(poses):
    t = np.array([rx for rx, _ in poses])
    return (len(t) - 1) / (t[-1] - t[0])


def test_publish_from_sim_streams_the_missions_flight_at_the_rate():
    ep = free_endpoint()
    out, col = collect(publish("--from", "sim", ROOT / "missions/obstacles.yaml", "--rate", 50,
                               "--listen", f"zenoh:{ep}", "--duration", 2.5), ep)  # fmt: skip
    assert "publishing mocap/cf1/pose, mocap/cf2/pose at 50 Hz" in out
    mission = make_mission("obstacles")
    path = expert_path(mission, steps=100)  # 5 s: longer than the stream
    for i, body in enumerate(("cf1", "cf2")):
        got = col.poses(f"mocap/{body}/pose")
        assert len(got) > 40 and rate_of(got) == pytest.approx(50.0, rel=0.15), len(got)
        poses = [p for _, p in got]
        assert all(p.valid and p.quality == 1.0 for p in poses)
        frames = [p.frame for p in poses]
        assert frames == sorted(frames) and len(set(frames)) == len(frames)
        # the mission's simulated flight: on the expert's path, and along it
        xy = np.array([p.position[:2] for p in poses])
        assert distance_to_path(xy, path[:, i, :2]).max() < 1e-3
        assert xy[-1, 0] > xy[0, 0] + 0.3  # the agents fly along +x
        assert abs(time.time() - poses[-1].t_s) < 5.0  # Unix time of the measurement
    assert col.poses("mocap/cf3/pose") == []


def test_publish_from_run_replays_the_recorded_states(tmp_path):
    run = tmp_path / "run"
    data = mission_data_for_run()
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(data))
    assert main(["fly", str(path), "--run-dir", str(run), "--quiet", "--rerun", "off"]) == 0
    rec = load_records(run)
    ep = free_endpoint()
    out, col = collect(publish("--from-run", run, "--rate", 100, "--listen", f"zenoh:{ep}"), ep)
    frames = int(out.split("published ")[1].split()[0])
    span_s = rec.t_s[-1] - rec.t_s[0]
    assert frames == pytest.approx(100 * span_s, rel=0.15), (frames, span_s)
    for i, body in enumerate(("cf1", "cf2")):
        got = col.poses(f"mocap/{body}/pose")
        assert rate_of(got) == pytest.approx(100.0, rel=0.15)
        xy = np.array([p.position[:2] for _, p in got])
        yaw = np.array([p.yaw_rad for _, p in got])
        recorded = rec.state[:, i]
        # every pose is one of the recorded states (float32 on the wire), in their order
        d = np.linalg.norm(xy[:, None, :] - recorded[None, :, :2], axis=-1)
        k = d.argmin(axis=1)
        assert d.min(axis=1).max() < 1e-5 and np.all(np.diff(k) >= 0)
        np.testing.assert_allclose(yaw, recorded[k, 2], atol=1e-5)
        assert k[-1] >= len(recorded) - 3  # to the end of the run


def expert_path(mission, steps):
    """The true states ``(steps + 1, N, 3)`` of the mission's policy flown on the lockstep sim
    without a safety chain (what ``--from sim`` streams)."""
    from drivers.sim import SimPlant
    from flightlab.plant import flight
    from flightlab.policies import make_policy

    plant = SimPlant.from_mission(mission)
    policy = make_policy(mission, mission.policy.type)
    with flight(plant):
        obs = plant.begin_episode(mission.starts)
        policy.reset(0)
        states = [plant.true_state]
        for _ in range(steps):
            plant.command(np.clip(policy.act(obs), plant.low, plant.high))
            obs = plant.observe()
            states.append(plant.true_state)
    return np.array(states)


def mission_data_for_run():
    from tests.conftest import mission_data

    data = mission_data("connectivity")
    data["episodes"] = {"count": 1, "max_steps": 30}
    return data


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--from-run", "/nonexistent/run"], ["--from-run:", "no readable mission.json"]),
        (["--from-run", "EMPTY"], ["no flight records here"]),
        (["--from", "sim", "missions/connectivity.yaml", "--from-run", "EMPTY"], ["--from-run:"]),
        (["--from", "sim", "missions/nope.yaml"], ["nope.yaml"]),
        (["--from", "sim", "missions/connectivity.yaml", "--rate", "0"], ["--rate", "above 0"]),
        (["--from", "sim", "missions/connectivity.yaml", "--listen", "tcp/127.0.0.1:7447"],
         ["--listen:", "write zenoh or zenoh:ENDPOINT"]),
        (["--from", "vcf", "missions/connectivity.yaml", "--truth", "zenoh:tcp/x"],
         ["--truth:", "not a zenoh endpoint"]),
        (["--from", "sim", "missions/connectivity.yaml", "--jump-body", "cf9"],
         ["--jump-body:", "cf9"]),
    ],
)  # fmt: skip
def test_bad_publish_flags_and_paths_get_one_line_and_exit_2(argv, words, capsys, tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "mission.json").write_text(json.dumps(make_mission().to_data()))
    argv = [str(tmp_path / "empty") if a == "EMPTY" else a for a in argv]
    assert_bad_input(capsys, ["mocap", "publish", *argv], *words)
