"""End to end: ``flightlab fly`` on every shipped mission, and the summary against the records."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time

import numpy as np
import pytest

from drivers.sim import SimPlant
from flightlab.cli import main
from flightlab.clock import ManualClock
from flightlab.mission import load_mission
from flightlab.records import load_records
from flightlab.runner import run_flight
from tests.conftest import MISSIONS, ROOT, make_mission
from tests.helpers import recompute


def fly_cli(mission_path, tmp_path, *extra):
    run_dir = tmp_path / "run"
    code = main(["fly", str(mission_path), "--run-dir", str(run_dir), "--quiet", *extra])
    return code, run_dir


@pytest.mark.parametrize("path", MISSIONS, ids=lambda p: p.stem)
def test_every_shipped_mission_flies_and_summary_matches_records(path, tmp_path):
    code, run_dir = fly_cli(path, tmp_path, "--episodes", "2")
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["outcome"] == "completed"
    assert code == (3 if summary["violation_ticks"] else 0)
    mission_data = json.loads((run_dir / "mission.json").read_text())
    assert (
        mission_data
        == load_mission(path)
        .replace(
            episodes=load_mission(path).episodes.__class__(2, load_mission(path).episodes.max_steps)
        )
        .to_data()
    )
    rec = load_records(run_dir)
    figures = recompute(mission_data, rec)
    assert summary["violations"] == figures["violations"]
    assert summary["violation_ticks"] == sum(figures["violations"].values())
    assert summary["min_separation_m"] == pytest.approx(figures["min_sep"], abs=1e-12)
    assert summary["max_separation_m"] == pytest.approx(figures["max_sep"], abs=1e-12)
    if "min_clear" in figures:
        assert summary["min_obstacle_clearance_m"] == pytest.approx(figures["min_clear"], abs=1e-12)
    acted = np.isfinite(rec.executed).all(axis=(1, 2))
    assert summary["steps"] == int(acted.sum())
    assert summary["ticks"] == len(rec.tick)
    assert summary["episodes"] == 2 == len(rec.episodes)
    assert summary["success_rate"] == np.mean([e["success"] for e in rec.episodes])
    for key in ("p50", "p99", "max"):
        assert summary["tick_compute_s"][key] >= 0.0
    assert summary["tick_compute_s"]["max"] == pytest.approx(rec.compute_s[acted].max())
    assert summary["deadline_misses"] == int((~rec.deadline_met).sum())


@pytest.mark.parametrize("name", ["connectivity"])
def test_goto_reaches_goals_on_collision_free_missions(name, tmp_path):
    code, run_dir = fly_cli(ROOT / "missions" / f"{name}.yaml", tmp_path)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert code == 0
    assert summary["success_rate"] == 1.0
    assert summary["violation_ticks"] == 0
    rec = load_records(run_dir)
    m = load_mission(ROOT / "missions" / f"{name}.yaml")
    last = rec.state[rec.terminal == 1]
    assert np.all(np.linalg.norm(last[..., :2] - m.goals, axis=-1) <= m.reward.delta_m)


def test_crossing_paths_collide_without_a_barrier(tmp_path):
    code, run_dir = fly_cli(
        ROOT / "missions/collision.yaml",
        tmp_path,
        "--episodes",
        "1",
        "--policy",
        "goto",
        "--chain",
        "none",
    )
    summary = json.loads((run_dir / "summary.json").read_text())
    assert code == 3
    assert summary["violations"]["collision"] > 0


def test_records_hold_every_layer_and_the_reward(tmp_path):
    m = make_mission(
        episodes={"count": 1, "max_steps": 50}, safety={"chain": [{"layer": "bounds"}]}
    )

    class Overshoot:
        """Proposes twice the bounds: the bounds layer must clip every tick."""

        def reset(self, episode):
            pass

        def act(self, obs):
            return np.tile([1.0, 3.0], (2, 1))

    clock = ManualClock()
    plant = SimPlant.from_mission(m, clock=clock)
    result = run_flight(m, plant, Overshoot(), tmp_path / "r", clock=clock, policy_name="test")
    rec = load_records(tmp_path / "r")
    acted = rec.terminal == 0
    np.testing.assert_array_equal(rec.proposed[acted], np.tile([1.0, 3.0], (acted.sum(), 2, 1)))
    np.testing.assert_array_equal(rec.executed[acted], np.tile([0.5, 1.5], (acted.sum(), 2, 1)))
    assert (rec.layer_reasons[acted, 0] == "clipped").all()
    assert (rec.intervened[acted] == "bounds").all()
    assert result.summary["interventions"] == {"bounds": int(acted.sum())}
    assert np.isnan(rec.executed[~acted]).all()
    assert rec.reward[0] == 0.0 and np.all(rec.reward[1:] > 0)


def test_a_killed_flight_keeps_its_records(tmp_path):
    run_dir = tmp_path / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "flightlab.cli",
            "fly",
            str(ROOT / "missions/connectivity.yaml"),
            "--episodes",
            "100000",
            "--run-dir",
            str(run_dir),
            "--quiet",
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 30
        db = run_dir / "records.sqlite"
        while time.monotonic() < deadline and not db.exists():
            time.sleep(0.1)
        time.sleep(2.5)  # at least two commits (every second)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not (run_dir / "summary.json").exists()
    rec = load_records(run_dir)  # readable after a kill -9
    assert len(rec.tick) > 100
    np.testing.assert_array_equal(rec.tick, np.arange(len(rec.tick)))
    con = sqlite3.connect(run_dir / "records.sqlite")
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    con.close()
