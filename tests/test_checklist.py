"""The pre-flight checklist against virtual Crazyflies: a passing report, each fault knob failing
exactly its check with its fix line, a failed checklist blocking ``fly``, ``--skip-checklist``
recorded, and the mission checks on the sim backend."""

from __future__ import annotations

import json

import pytest
import yaml

from drivers.vcf import SupervisorState, VcfFaults, VcfServer, vehicles_for
from flightlab import errors
from flightlab.checklist.report import FAIL, PASS, SKIP, WARN, Check, Report
from flightlab.checklist.run import find_passing, fingerprint
from flightlab.cli import main
from flightlab.config import parse
from flightlab.mission import load_mission
from flightlab.records import load_records
from flightlab.settings.checklist import ChecklistConfig, load_checklist_config
from tests.conftest import ROOT, mission_data

FAST = {"takeoff_duration_s": 0.3, "land_duration_s": 0.3, "connect_timeout_s": 2.0}
#: A short window keeps each checklist to about two seconds.
QUICK = {"link": {"window_s": 1.0}}


@pytest.fixture(autouse=True)
def _toc_cache_in_tmp(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))


def write_mission(tmp_path, episodes=None):
    data = mission_data("connectivity")
    # Goals 0.6 m ahead: the dry run and the flights reach them in a few seconds.
    for agent in data["agents"]:
        agent["start"][2] = 0.0
        agent["goal"] = [agent["start"][0] + 0.6, agent["start"][1]]
    data["crazyflie"] = {**FAST, "cache_dir": str(tmp_path / "toc")}
    checklist = tmp_path / "checklist.yaml"
    checklist.write_text(yaml.safe_dump(QUICK))
    data["crazyflie"]["checklist"] = str(checklist)
    if episodes:
        data["episodes"] = episodes
    path = tmp_path / "connectivity-cf.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def serve(mission, faults=None, fault_agent=None, offset=None):
    starts = [list(a.start) for a in mission.agents]
    if offset is not None:
        starts[fault_agent][0] += offset
    vehicles = vehicles_for(
        mission.n_agents, starts, [a.name for a in mission.agents], faults, fault_agent
    )
    return VcfServer(vehicles).start()


def checklist(path, tmp_path, uris, *extra, name="checklist"):
    run_dir = tmp_path / name
    argv = ["checklist", str(path), "--backend", "crazyflie", "--uri", ",".join(uris)]
    code = main([*argv, "--yes", "--run-dir", str(run_dir), *extra])
    return code, json.loads((run_dir / "checklist.json").read_text())


def not_passed(report):
    return {c["id"]: c["verdict"] for c in report["checks"] if c["verdict"] != PASS}


def test_a_passing_checklist_clears_a_crazyflie_flight(tmp_path, capsys):
    path = write_mission(tmp_path, episodes={"count": 1, "max_steps": 40})
    mission = load_mission(path)
    server = serve(mission)
    try:
        code, report = checklist(path, tmp_path, server.uris, "--runs-dir", str(tmp_path))
        out = capsys.readouterr().out
        assert code == errors.EXIT_OK, out
        assert report["passed"] and not not_passed(report)
        ids = {c["id"] for c in report["checks"]}
        for name in ("cf1", "cf2"):
            for check in ("connect", "firmware", "supervisor", "battery", "link.latency",
                          "link.telemetry", "estimate", "still", "start", "arm"):  # fmt: skip
                assert f"{name}.{check}" in ids
        assert {"mission.policy", "mission.cbf", "mission.dry_run", "operator.1"} <= ids
        # Every check reports what it measured and the threshold it was held to.
        assert all(c["measured"] and c["threshold"] for c in report["checks"])
        assert "checklist PASSED" in out and "cf1.battery" in out
        assert report["fingerprint"] == fingerprint(mission) and report["uris"] == server.uris
        # The same mission and vehicles now fly without --skip-checklist.
        run_dir = tmp_path / "flight"
        argv = ["fly", str(path), "--backend", "crazyflie", "--uri", ",".join(server.uris)]
        argv += ["--runs-dir", str(tmp_path), "--run-dir", str(run_dir), "--quiet"]
        assert main([*argv, "--rerun", "off"]) == errors.EXIT_OK
    finally:
        server.stop()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["preflight"]["skipped"] is False
    assert summary["preflight"]["checklist"] == str(tmp_path / "checklist" / "checklist.json")
    assert any(e["kind"] == "preflight" for e in load_records(run_dir).events)


FAULTS = [
    # knob, vehicle offset, the one check that does not pass, its verdict, words of its fix
    (VcfFaults(battery_start_v=3.75, battery_drain_v_per_s=0.0), None, "battery", FAIL, "charge"),
    (VcfFaults(loss=0.3, seed=4), None, "link.telemetry", WARN, "telemetry is being lost"),
    (VcfFaults(latency_s=0.012), None, "link.latency", WARN, "the link is slow"),
    (VcfFaults(mute=True), None, "connect", FAIL, "the peer is silent"),
    (VcfFaults(no_positioning=True), None, "estimate", FAIL, "positioning system"),
    (VcfFaults(locked=True), None, "supervisor", FAIL, "reboot the vehicle"),
    (None, 0.5, "start", FAIL, "place cf2 at its mission start"),
]


@pytest.mark.parametrize("faults, offset, check, verdict, fix", FAULTS, ids=[f[2] for f in FAULTS])
def test_each_fault_knob_fails_exactly_its_check(tmp_path, faults, offset, check, verdict, fix):
    path = write_mission(tmp_path)
    mission = load_mission(path)
    server = serve(mission, faults, fault_agent=1, offset=offset)
    try:
        code, report = checklist(path, tmp_path, server.uris)
    finally:
        server.stop()
    bad = not_passed(report)
    # Checks that need the failed one are not run (and say so); nothing else is amiss.
    assert {k: v for k, v in bad.items() if v != SKIP} == {f"cf2.{check}": verdict}
    skipped = [c for c in report["checks"] if c["verdict"] == SKIP]
    assert all(c["id"].startswith("cf2.") and f"fix cf2.{check}" in c["fix"] for c in skipped)
    found = next(c for c in report["checks"] if c["id"] == f"cf2.{check}")
    assert fix in found["fix"]
    assert code == (errors.EXIT_OK if verdict == WARN else errors.EXIT_NOT_CLEARED)
    assert report["passed"] is (verdict == WARN)


def test_a_failed_checklist_blocks_the_flight(tmp_path, capsys):
    path = write_mission(tmp_path)
    mission = load_mission(path)
    server = serve(mission, VcfFaults(locked=True), fault_agent=0)
    try:
        code, _ = checklist(path, tmp_path, server.uris, "--runs-dir", str(tmp_path))
        assert code == errors.EXIT_NOT_CLEARED
        capsys.readouterr()
        run_dir = tmp_path / "flight"
        argv = ["fly", str(path), "--backend", "crazyflie", "--uri", ",".join(server.uris)]
        code = main([*argv, "--runs-dir", str(tmp_path), "--run-dir", str(run_dir), "--quiet"])
        snaps = [server.snapshot(k) for k in range(2)]
    finally:
        server.stop()
    assert code == errors.EXIT_NOT_CLEARED
    err = capsys.readouterr().err.strip()
    assert (
        len(err.splitlines()) == 1 and "take-off refused" in err and "failed (cf1.supervisor" in err
    )
    assert "--skip-checklist" in err
    assert not run_dir.exists()  # nothing written, nothing connected
    assert not any(s["motors_running"] for s in snaps)


def test_skip_checklist_is_recorded_in_the_events_and_summary(tmp_path):
    path = write_mission(tmp_path, episodes={"count": 1, "max_steps": 30})
    mission = load_mission(path)
    server = serve(mission)
    try:
        run_dir = tmp_path / "flight"
        argv = ["fly", str(path), "--backend", "crazyflie", "--uri", ",".join(server.uris)]
        argv += ["--runs-dir", str(tmp_path), "--run-dir", str(run_dir), "--quiet"]
        assert main([*argv, "--rerun", "off", "--skip-checklist"]) == errors.EXIT_OK
    finally:
        server.stop()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["preflight"] == {
        "checklist": None,
        "skipped": True,
        "message": "--skip-checklist: flown without a pre-flight checklist",
    }
    records = load_records(run_dir)
    assert records.meta["preflight"]["skipped"] is True
    assert [e["message"] for e in records.events if e["kind"] == "preflight"] == [
        "--skip-checklist: flown without a pre-flight checklist"
    ]


def test_the_sim_checklist_runs_the_mission_checks(tmp_path, capsys):
    path = ROOT / "missions" / "collision.yaml"
    run = ["checklist", str(path), "--yes", "--runs-dir", str(tmp_path)]
    assert main([*run, "--run-dir", str(tmp_path / "ok")]) == errors.EXIT_OK
    report = json.loads((tmp_path / "ok" / "checklist.json").read_text())
    assert {c["id"] for c in report["checks"] if c["measured"] == "simulated"} == {
        "cf1.vehicle",
        "cf2.vehicle",
    }
    # A policy that does not reach the goals fails the dry run, naming its records.
    code = main([*run, "--policy", "random", "--run-dir", str(tmp_path / "random")])
    report = json.loads((tmp_path / "random" / "checklist.json").read_text())
    assert code == errors.EXIT_NOT_CLEARED
    assert not_passed(report) == {"mission.dry_run": FAIL}
    assert (tmp_path / "random" / "dry-run" / "summary.json").is_file()
    # A checkpoint that does not load fails the policy check; the dry run is then not run.
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    code = main([*run, "--policy", str(bad), "--run-dir", str(tmp_path / "bad")])
    report = json.loads((tmp_path / "bad" / "checklist.json").read_text())
    assert not_passed(report) == {"mission.policy": FAIL, "mission.dry_run": SKIP}


def test_unanswered_confirmations_fail(tmp_path, monkeypatch):
    import io

    monkeypatch.setattr("sys.stdin", io.StringIO(""))  # not a terminal: nobody to ask
    path = ROOT / "missions" / "collision.yaml"
    code = main(["checklist", str(path), "--run-dir", str(tmp_path / "c")])
    report = json.loads((tmp_path / "c" / "checklist.json").read_text())
    assert code == errors.EXIT_NOT_CLEARED
    assert not_passed(report) == {"operator.1": FAIL, "operator.2": FAIL, "operator.3": FAIL}


def test_find_passing_wants_the_same_mission_and_vehicles_and_a_fresh_report(tmp_path):
    mission = load_mission(ROOT / "missions" / "collision.yaml")
    uris = ["udp://127.0.0.1:1", "udp://127.0.0.1:2"]
    d = tmp_path / "c1"
    d.mkdir()
    report = {"backend": "crazyflie", "fingerprint": fingerprint(mission), "uris": uris}
    (d / "checklist.json").write_text(
        json.dumps({**report, "passed": True, "created_unix_s": 1000.0})
    )
    assert (
        find_passing(tmp_path, mission, uris, 30, now_unix_s=1000.0 + 29 * 60)[0]
        == d / "checklist.json"
    )
    path, why = find_passing(tmp_path, mission, uris, 30, now_unix_s=1000.0 + 31 * 60)
    assert path is None and "passed 31 min ago" in why
    assert find_passing(tmp_path, mission, uris[::-1], 30, now_unix_s=1000.0)[0] is None
    other = mission.replace(seed=mission.seed + 1)
    assert find_passing(tmp_path, other, uris, 30, now_unix_s=1000.0)[0] is None


def test_the_shipped_checklist_file_spells_out_the_defaults():
    assert load_checklist_config(ROOT / "checklists" / "default.yaml") == ChecklistConfig()


def test_checklist_file_errors_name_the_file_and_field(tmp_path):
    bad = tmp_path / "c.yaml"
    bad.write_text("link:\n  latency_warn_ms: 60\n")
    with pytest.raises(
        errors.ConfigError, match=r"c.yaml: link.latency_fail_ms: must not be below"
    ):
        load_checklist_config(bad)
    with pytest.raises(errors.ConfigError, match="--checklist: .*no such file"):
        load_checklist_config(tmp_path / "missing.yaml")
    with pytest.raises(errors.ConfigError, match="estimate.still_cm: unknown key"):
        parse(ChecklistConfig, {"estimate": {"still_cm": 2}})


def test_the_report_needs_a_fix_line_for_anything_but_pass():
    with pytest.raises(ValueError, match="needs a line"):
        Check("cf1.battery", "3.5 V", ">= 3.8 V", FAIL)
    r = Report([Check("a", "1", "2", PASS), Check("b", "1", "2", WARN, "do x")])
    assert r.passed and "WARN b: do x" in r.table()
    assert not Report([Check("c", "-", "-", SKIP, "fix a first")]).passed


@pytest.mark.parametrize(
    "faults, rate_hz, bad",
    [
        (None, 100.0, {}),
        ("swap", 100.0, {"mocap.cf1.agree": FAIL, "mocap.cf2.agree": FAIL}),
        (None, 50.0, {"mocap.cf1.rate": FAIL, "mocap.cf2.rate": FAIL}),
    ],
    ids=["tracked", "swapped-bodies", "low-rate"],
)
def test_the_mocap_checks(tmp_path, faults, rate_hz, bad):
    from drivers import mocap_publish as mp
    from tests.test_mocap_flight import World

    path = write_mission(tmp_path)
    knobs = mp.PublishFaults(swap=(0, 1)) if faults == "swap" else mp.PublishFaults()
    world = World(path, knobs, rate_hz=rate_hz)
    try:
        code, report = checklist(
            path, tmp_path, world.server.uris, "--mocap", f"zenoh:{world.mocap_ep}"
        )
    finally:
        world.close()
    ids = {c["id"] for c in report["checks"]}
    for body in ("cf1", "cf2"):
        assert {f"mocap.{body}.{k}" for k in ("tracked", "rate", "jitter", "agree")} <= ids
    assert not_passed(report) == bad
    assert code == (errors.EXIT_OK if not bad else errors.EXIT_NOT_CLEARED)


def test_the_optional_emergency_stop_check_locks_the_vehicle(tmp_path):
    path = write_mission(tmp_path)
    (tmp_path / "checklist.yaml").write_text(yaml.safe_dump({**QUICK, "emergency_stop": True}))
    mission = load_mission(path)
    server = serve(mission)
    try:
        code, report = checklist(path, tmp_path, server.uris)
        states = [server.snapshot(k)["state"] for k in range(2)]
    finally:
        server.stop()
    assert code == errors.EXIT_OK and not not_passed(report)
    estops = [c for c in report["checks"] if c["id"].endswith(".estop")]
    assert len(estops) == 2 and all("reboot it" in c["measured"] for c in estops)
    assert all(s is SupervisorState.LOCKED for s in states)  # the vcf's own state
