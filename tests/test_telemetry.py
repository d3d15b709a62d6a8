"""Rerun telemetry: the saved recording against the flight records, replay, every mode's edges.

Recordings are read back with rerun's own reader (``rerun.chunk.RrdReader``); figures are
recomputed from the records by hand, not with the telemetry's code.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import yaml

from drivers.sim import SimPlant
from flightlab.cli import main
from flightlab.clock import ManualClock
from flightlab.policies import make_policy
from flightlab.records import load_records
from flightlab.runner import run_flight
from flightlab.telemetry import RerunTarget, barrier_for, open_flight_telemetry
from flightlab.telemetry.scene import link_colors
from safety.chain import build_chain
from tests.conftest import ROOT, make_mission, mission_data
from tests.test_train import TINY

F32 = 1e-6  # positions travel as float32; these missions stay within a few metres

FLIGHT_ENTITIES = [
    "/world/agents",
    "/world/headings",
    "/world/trails",
    "/world/links",
    "/world/collision",
    "/world/connectivity",
    "/series/separation",
    "/series/barrier",
    "/series/action/v",
    "/series/action/omega",
    "/series/timing",
    "/layers/cbf",
    "/layers/shield",
    "/events",
]


# -- reading recordings back ------------------------------------------------------------------------


def store(path):
    return rr.chunk.RrdReader(str(path)).store()


def chunks(source, entity):
    return source.stream().filter(content=entity).to_chunks()


def column(source, entity, component, timeline="tick"):
    """``(times, values)`` of one temporal component, in time order."""
    times, values = [], []
    for chunk in chunks(source, entity):
        batch = chunk.to_record_batch()
        if timeline not in batch.schema.names or component not in batch.schema.names:
            continue
        times += batch.column(timeline).cast("int64").to_pylist()
        values += batch.column(component).to_pylist()
    order = np.argsort(times, kind="stable")
    return np.asarray(times, dtype=np.int64)[order], [values[i] for i in order]


def events(source):
    """``(ticks, texts, levels)`` of the ``events`` text log."""
    ticks, text = column(source, "/events", "TextLog:text")
    _, level = column(source, "/events", "TextLog:level")
    return ticks, [t[0] for t in text], [lv[0] for lv in level]


def static(source, entity, component):
    for chunk in chunks(source, entity):
        batch = chunk.to_record_batch()
        if "tick" not in batch.schema.names and component in batch.schema.names:
            return batch.column(component).to_pylist()[0]
    raise AssertionError(f"no static {component} on {entity}")


def temporal_components(source, entity):
    names = set()
    for chunk in chunks(source, entity):
        batch = chunk.to_record_batch()
        if "tick" in batch.schema.names:
            names |= {n for n in batch.schema.names if ":" in n}
    return sorted(names)


def separations_by_hand(state):
    pos = state[..., :2]
    n = pos.shape[1]
    return np.stack(
        [np.hypot(*(pos[:, i] - pos[:, j]).T) for i, j in itertools.combinations(range(n), 2)],
        axis=1,
    )


def fly_cli(mission_path, run_dir, *extra):
    return main(["fly", str(mission_path), "--run-dir", str(run_dir), "--quiet", *extra])


def fly_with_telemetry(mission, run_dir, target=None, policy=None, announce=None):
    """One flight through ``run_flight`` on a manual clock, recorded in ``run_dir``."""
    clock = ManualClock()
    chain = build_chain(mission)
    lines = []
    tel = open_flight_telemetry(
        target or RerunTarget("save"),
        run_dir / "recording.rrd",
        mission,
        chain.names,
        barrier_for(mission, chain),
        announce=announce or lines.append,
    )
    with tel:
        result = run_flight(
            mission,
            SimPlant.from_mission(mission, clock=clock),
            policy or make_policy(mission, mission.policy.type),
            run_dir,
            clock=clock,
            chain=chain,
            telemetry=tel,
        )
    return result, load_records(run_dir), lines


def write_mission(tmp_path, name="connectivity", **changes):
    data = mission_data(name)
    data.update(changes)
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


# -- the saved recording ----------------------------------------------------------------------------


def test_saved_recording_equals_the_flight_records(tmp_path):
    run = tmp_path / "run"
    assert fly_cli(ROOT / "missions/connectivity.yaml", run, "--episodes", "2") == 0
    rec = load_records(run)
    s = store(run / "recording.rrd")
    assert set(FLIGHT_ENTITIES) <= set(s.schema().entity_paths())
    assert len(rr.chunk.RrdReader(str(run / "recording.rrd")).blueprints()) == 1

    # World: at 20 Hz (below the 30 Hz world rate) every tick, positions as recorded.
    ticks, pos = column(s, "/world/agents", "Points3D:positions")
    np.testing.assert_array_equal(ticks, rec.tick)
    pos = np.array(pos)
    np.testing.assert_allclose(pos[..., :2], rec.state[..., :2], atol=F32)
    assert np.all(pos[..., 2] == 0.0)
    assert static(s, "/world/agents", "Points3D:labels") == ["cf1", "cf2"]
    _, vec = column(s, "/world/headings", "Arrows3D:vectors")
    heading = np.arctan2(np.array(vec)[..., 1], np.array(vec)[..., 0])
    np.testing.assert_allclose(np.cos(heading - rec.state[..., 2]), 1.0, atol=1e-6)

    # Separations (float64) against a recomputation from the recorded states, then the limits.
    ticks, sep = column(s, "/series/separation", "Scalars:scalars")
    np.testing.assert_array_equal(ticks, rec.tick)
    sep = np.array(sep)
    np.testing.assert_allclose(sep[:, :1], separations_by_hand(rec.state), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(sep[:, 1:], np.tile([0.3, 1.5], (len(rec.tick), 1)))

    # The CBF layer's first row: look-ahead points 0.05 m ahead, d_min tightened by 2 l.
    _, h = column(s, "/series/barrier", "Scalars:scalars")
    th = rec.state[..., 2]
    ahead = rec.state[..., :2] + 0.05 * np.stack([np.cos(th), np.sin(th)], axis=-1)
    h_coll = np.hypot(*(ahead[:, 0] - ahead[:, 1]).T) - (0.3 + 0.1)
    np.testing.assert_allclose(np.array(h)[:, 0], h_coll, atol=1e-12)

    # Actions and timing on the ticks that acted (not on terminal rows).
    acted = np.isfinite(rec.executed).all(axis=(1, 2))
    ticks, v = column(s, "/series/action/v", "Scalars:scalars")
    np.testing.assert_array_equal(ticks, rec.tick[acted])
    v = np.array(v)
    np.testing.assert_array_equal(v[:, 0::2], rec.proposed[acted][..., 0])
    np.testing.assert_array_equal(v[:, 1::2], rec.executed[acted][..., 0])
    _, timing = column(s, "/series/timing", "Scalars:scalars")
    np.testing.assert_allclose(np.array(timing)[:, 0], rec.compute_s[acted] * 1e3, rtol=1e-12)

    # Events: take-off first, the two episode ends, landing last.
    _, text, _ = events(s)
    assert text[0].startswith("takeoff") and text[-1].startswith("landing")
    assert sum(t.startswith("episode") for t in text) == 2


def test_world_is_decimated_and_series_are_not(tmp_path):
    m = make_mission(rate_hz=100, episodes={"count": 1, "max_steps": 45})
    assert m.telemetry.rerun_world_hz == 30.0
    _, rec, _ = fly_with_telemetry(m, tmp_path / "run")
    s = store(tmp_path / "run" / "recording.rrd")
    world, _ = column(s, "/world/agents", "Points3D:positions")
    every_4th = rec.tick[(rec.step % 4 == 0) | (rec.terminal != 0)]  # ceil(100 / 30) = 4
    np.testing.assert_array_equal(world, every_4th)
    ticks, _ = column(s, "/series/separation", "Scalars:scalars")
    np.testing.assert_array_equal(ticks, rec.tick)
    trails, strips = column(s, "/world/trails", "LineStrips3D:strips")
    assert np.all((rec.step[trails] % 10 == 0) | (rec.terminal[trails] != 0))  # 10 Hz
    np.testing.assert_allclose(
        np.array(strips[-1][0])[-1, :2], rec.state[trails[-1], 0, :2], atol=F32
    )


def test_watchdog_trips_and_layer_fallbacks_are_text_logs(tmp_path):
    # Low battery: both vehicles trip battery_low (LAND) at 2.5 s.
    m = make_mission(sim={"faults": {"battery_start_v": 3.85, "battery_drain_v_per_s": 0.02}})
    result, rec, _ = fly_with_telemetry(m, tmp_path / "a")
    assert result.outcome == "aborted"
    s = store(tmp_path / "a" / "recording.rrd")
    ticks, text, level = events(s)
    trips = [(int(k), t, lv) for k, t, lv in zip(ticks, text, level) if "battery_low" in t]
    assert [t.split(":")[0] for _, t, _ in trips] == [
        "battery_low (agent cf1)",
        "battery_low (agent cf2)",
    ]
    assert {lv for _, _, lv in trips} == {"ERROR"}  # the response is LAND
    assert {k for k, _, _ in trips} == {e["tick"] for e in rec.events if e["kind"] == "battery_low"}

    # A shield with no resampling noise cannot find another action: it stops everyone.
    data = mission_data("collision")
    data["safety"] = {"chain": [{"layer": "shield", "noise_std": 0.0, "max_tries": 1}]}
    data["policy"] = {"type": "hazard"}
    data["episodes"] = {"count": 1, "max_steps": 80}
    from flightlab.mission import mission_from_data

    _, rec, _ = fly_with_telemetry(mission_from_data(data), tmp_path / "b")
    reasons = rec.layer_reasons[:, 0]
    assert "fallback_stop" in set(reasons)
    s = store(tmp_path / "b" / "recording.rrd")
    ticks, text, _ = events(s)
    starts = [k for k in range(len(reasons)) if reasons[k] == "fallback_stop"]
    onsets = [k for k in starts if k == 0 or reasons[k - 1] != "fallback_stop"]
    logged = [int(k) for k, t in zip(ticks, text) if t.startswith("shield: fallback_stop -")]
    ended = [int(k) for k, t in zip(ticks, text) if t.startswith("shield: fallback_stop ended")]
    # an ending is logged where another reason follows (a terminal row has none)
    follows = [(k + 1, reasons[k], reasons[k + 1]) for k in range(len(reasons) - 1)]
    assert ended == [k for k, a, b in follows if a == "fallback_stop" and b not in (a, "")]
    assert ended  # the stop ends at least once in this flight
    assert logged == onsets
    # The shield's lane holds the reason from every change on.
    lane_ticks, lane = column(s, "/layers/shield", "StateChange:state")
    changes = [k for k in range(len(reasons)) if k == 0 or reasons[k] != reasons[k - 1]]
    np.testing.assert_array_equal(lane_ticks, changes)
    assert [x[0] for x in lane] == [reasons[k] for k in changes]


def test_a_deadlock_is_a_warning_and_ends_the_episode_in_the_recording(tmp_path):
    from flightlab.mission import mission_from_data
    from tests.conftest import ring_data

    data = ring_data(8)
    data["safety"]["chain"] = [{"layer": "cbf", "circulation_gain": 0.0}]
    _, rec, _ = fly_with_telemetry(mission_from_data(data), tmp_path / "r")
    (event,) = [e for e in rec.events if e["kind"] == "deadlock"]
    ticks, text, level = events(store(tmp_path / "r" / "recording.rrd"))
    logged = [(int(k), lv) for k, t, lv in zip(ticks, text, level) if t.startswith("deadlock")]
    assert logged == [(event["tick"], "WARN")]
    steps = rec.episodes[0]["steps"]
    assert (f"episode 0 ended: deadlock after {steps} steps", "WARN") in zip(text, level)


# -- replay -------------------------------------------------------------------------------------------


def test_replay_from_records_equals_the_live_recording(tmp_path, capsys):
    run = tmp_path / "run"
    assert fly_cli(ROOT / "missions/obstacles.yaml", run, "--episodes", "1") == 0
    assert main(["replay", str(run), "--out", str(tmp_path / "replay.rrd")]) == 0
    assert "replay.rrd" in capsys.readouterr().out
    live, again = store(run / "recording.rrd"), store(tmp_path / "replay.rrd")
    entities = sorted(set(live.schema().entity_paths()) - {"/run"})
    assert entities == sorted(set(again.schema().entity_paths()) - {"/run"})
    compared = 0
    for entity in entities:
        components = temporal_components(live, entity)
        assert components == temporal_components(again, entity), entity
        for comp in components:
            if comp in ("flight_time", "tick"):
                continue
            a, b = column(live, entity, comp), column(again, entity, comp)
            np.testing.assert_array_equal(a[0], b[0], err_msg=f"{entity} {comp}")
            assert a[1] == b[1], f"{entity} {comp}"
            compared += 1
    assert compared >= 15


def test_off_writes_no_recording_and_replay_rebuilds_one(tmp_path):
    run = tmp_path / "run"
    assert (
        fly_cli(ROOT / "missions/connectivity.yaml", run, "--episodes", "1", "--rerun", "off") == 0
    )
    assert not list(run.glob("*.rrd"))
    assert main(["replay", str(run)]) == 0
    rec = load_records(run)
    ticks, pos = column(store(run / "replay.rrd"), "/world/agents", "Points3D:positions")
    np.testing.assert_array_equal(ticks, rec.tick)
    np.testing.assert_allclose(np.array(pos)[..., :2], rec.state[..., :2], atol=F32)


def test_replay_of_a_missing_or_corrupt_run_is_one_line_and_exit_2(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such run directory" in err[0]
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "records.sqlite").write_bytes(b"this is not a database" * 100)
    assert main(["replay", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unreadable flight records" in err[0] and "Traceback" not in err[0]
    assert not (bad / "replay.rrd").exists()


# -- modes --------------------------------------------------------------------------------------------


def fallback_seconds(err):
    found = re.search(r"cannot spawn a viewer: (.*); saving to .* \(after ([0-9.]+) s\)", err)
    assert found, err
    return found.group(1), float(found.group(2))


def test_spawn_without_a_display_falls_back_to_save_at_once(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    run = tmp_path / "run"
    t0 = time.monotonic()
    assert (
        fly_cli(ROOT / "missions/connectivity.yaml", run, "--episodes", "1", "--rerun", "spawn")
        == 0
    )
    wall = time.monotonic() - t0
    why, after_s = fallback_seconds(capsys.readouterr().err)
    assert "no display" in why and after_s < 0.5
    assert wall < 10.0
    rec = load_records(run)
    ticks, _ = column(store(run / "recording.rrd"), "/world/agents", "Points3D:positions")
    np.testing.assert_array_equal(ticks, rec.tick)


def test_spawn_with_an_unusable_display_falls_back_within_seconds(tmp_path, capsys, monkeypatch):
    display = ":4711"
    if Path(f"/tmp/.X11-unix/X{display[1:]}").exists():
        pytest.skip(f"an X server runs on {display}")
    monkeypatch.setenv("DISPLAY", display)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    run = tmp_path / "run"
    assert (
        fly_cli(ROOT / "missions/connectivity.yaml", run, "--episodes", "1", "--rerun", "spawn")
        == 0
    )
    why, after_s = fallback_seconds(capsys.readouterr().err)
    assert "exited" in why or "did not listen" in why
    assert after_s < 7.0  # SPAWN_TIMEOUT_S + SPAWN_SETTLE_S at the very worst
    assert (run / "recording.rrd").is_file() and (run / "summary.json").is_file()


def listening_addresses(port):
    """Local IPv4 addresses with a socket listening on ``port`` (from /proc/net/tcp)."""
    out = []
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        addr, p = local.split(":")
        if int(p, 16) == port and state == "0A":  # 0A: LISTEN
            out.append(socket.inet_ntoa(bytes.fromhex(addr)[::-1]))
    return out


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc/net/tcp")
def test_serve_binds_loopback_and_a_rerun_client_connects(tmp_path):
    lines = []
    m = make_mission()
    chain = build_chain(m)
    tel = open_flight_telemetry(
        RerunTarget("serve", port=0),
        tmp_path / "recording.rrd",
        m,
        chain.names,
        barrier_for(m, chain),
        announce=lines.append,
    )
    with tel:
        url = re.search(r"serving live on (\S+)", lines[0]).group(1)
        host, port = re.fullmatch(r"rerun\+http://([\d.]+):(\d+)/proxy", url).groups()
        assert host == "127.0.0.1"
        deadline = time.monotonic() + 5
        while not listening_addresses(int(port)) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert listening_addresses(int(port)) == ["127.0.0.1"]
        client = rr.RecordingStream("flightlab-test-client")
        client.set_sinks(rr.GrpcSink(url))
        client.log("probe", rr.TextLog("hello"))
        client.flush(timeout_sec=5.0)  # raises if it cannot reach the server
        client.disconnect()
    assert (tmp_path / "recording.rrd").is_file()


def test_serve_flight_prints_the_url_and_completes(tmp_path, capsys):
    run = tmp_path / "run"
    code = fly_cli(
        ROOT / "missions/connectivity.yaml",
        run,
        "--episodes",
        "1",
        "--rerun",
        "serve",
        "--rerun-port",
        "0",
    )
    assert code == 0
    err = capsys.readouterr().err
    assert re.search(r"serving live on rerun\+http://127\.0\.0\.1:\d+/proxy", err), err
    assert (run / "recording.rrd").is_file()


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the viewer's own file
def test_connect_streams_to_a_running_viewer_and_saves(tmp_path):
    from flightlab.telemetry.sinks import free_port

    port = free_port("127.0.0.1")
    proxy_file = tmp_path / "viewer.rrd"
    rerun = Path(sys.executable).with_name("rerun")
    proxy = subprocess.Popen(
        [
            str(rerun),
            "--serve-grpc",
            "--bind",
            "127.0.0.1",
            "--port",
            str(port),
            "--save",
            str(proxy_file),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=dict(os.environ, RERUN_APP_ONLY="true"),
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 10
        while not listening_addresses(port) and time.monotonic() < deadline:
            time.sleep(0.05)
        run = tmp_path / "run"
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        assert (
            fly_cli(
                ROOT / "missions/connectivity.yaml",
                run,
                "--episodes",
                "1",
                "--rerun",
                "connect",
                url,
            )
            == 0
        )
    finally:
        os.killpg(proxy.pid, signal.SIGINT)  # like Ctrl-C: the viewer finishes its file
        proxy.wait(timeout=10)
    rec = load_records(run)
    for path in (run / "recording.rrd", proxy_file):
        ticks, pos = column(rr.chunk.RrdReader(str(path)), "/world/agents", "Points3D:positions")
        np.testing.assert_array_equal(ticks, rec.tick, err_msg=str(path.name))
        np.testing.assert_allclose(np.array(pos)[..., :2], rec.state[..., :2], atol=F32)


BAD_RERUN = [
    (["--rerun", "connect", "garbage"], "is not a viewer URL"),
    (["--rerun", "connect"], "connect needs the viewer's URL"),
    (["--rerun", "save", "rerun+http://127.0.0.1:9876/proxy"], "only 'connect' takes a URL"),
    (["--rerun", "loud"], "unknown mode 'loud'"),
    (["--rerun", "serve", "--rerun-bind", "localhost"], "is not an IP address"),
    (["--rerun", "connect", "rerun+http://127.0.0.1:{free}/proxy"], "no viewer answers at"),
]


@pytest.mark.parametrize("extra, words", BAD_RERUN, ids=[w for _, w in BAD_RERUN])
def test_bad_rerun_arguments_are_one_line_and_exit_2(extra, words, tmp_path, capsys):
    from flightlab.telemetry.sinks import free_port

    extra = [x.replace("{free}", str(free_port("127.0.0.1"))) for x in extra]
    runs = tmp_path / "runs"
    code = main(["fly", str(ROOT / "missions/connectivity.yaml"), "--runs-dir", str(runs), *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("flightlab: error: --rerun") and words in err[0], err
    assert not runs.exists()  # nothing was flown or written


def test_serve_on_a_busy_port_says_how_to_get_a_free_one(tmp_path, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        code = main(
            [
                "fly",
                str(ROOT / "missions/connectivity.yaml"),
                "--runs-dir",
                str(tmp_path / "runs"),
                "--rerun",
                "serve",
                "--rerun-port",
                str(port),
            ]
        )
    err = capsys.readouterr().err
    assert code == 2 and "--rerun-port 0" in err
    assert not (tmp_path / "runs").exists()


# -- training ---------------------------------------------------------------------------------------


def test_training_records_episodes_and_every_fit_of_h(tmp_path):
    path = write_mission(tmp_path, "collision", **TINY)
    out = tmp_path / "train"
    assert (
        main(["train", str(path), "--arm", "cbf", "--episodes", "2", "--out", str(out), "--quiet"])
        == 0
    )
    eps = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    s = store(out / "recording.rrd")
    ticks, ret = column(s, "/train/return", "Scalars:scalars", timeline="episode")
    np.testing.assert_array_equal(ticks, [e["episode"] for e in eps])
    np.testing.assert_allclose(np.array(ret)[:, 0], [e["return"] for e in eps])
    _, success = column(s, "/train/success", "Scalars:scalars", timeline="episode")
    assert [x[0] for x in success] == [float(e["success"]) for e in eps]
    _, viol = column(s, "/train/violations", "Scalars:scalars", timeline="episode")
    assert [x[0] for x in viol] == [e["violations"]["collision"] for e in eps]
    refits, images = column(s, "/train/barrier/h", "Image:buffer", timeline="refit")
    summary = json.loads((out / "summary.json").read_text())
    np.testing.assert_array_equal(refits, np.arange(1, summary["cbf_refits"] + 1))
    assert len(images[0][0]) == 161 * 161 * 3  # one RGB image per fit


# -- pieces -------------------------------------------------------------------------------------------


def test_link_colours_run_green_to_red_towards_the_connectivity_limit():
    c = link_colors(np.array([0.1, 0.6, 0.85, 1.0, 1.2]), 1.0).astype(int)
    assert c[0].tolist() == c[1].tolist() == [40, 170, 40]  # far inside: green
    assert c[2][0] > 200 and c[2][1] > 150  # 85 %: yellow
    assert c[3][0] > 200 and c[3][1] < 60  # at the limit: red
    assert c[4].tolist() == [200, 0, 200]  # broken: magenta


def test_rerun_off_costs_no_rerun_import():
    code = (
        "import sys; from flightlab.telemetry import RerunTarget, open_flight_telemetry; "
        "t = open_flight_telemetry(RerunTarget('off'), 'x.rrd', None, (), None); "
        "t.tick(None); t.close(); sys.exit(1 if 'rerun' in sys.modules else 0)"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
