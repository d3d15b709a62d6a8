"""Missions: every shipped mission validates; every kind of mistake gives one clear line, exit 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from flightlab.cli import main
from flightlab.errors import ConfigError
from flightlab.mission import load_mission, mission_from_data
from tests.conftest import MISSIONS, ROOT, mission_data


@pytest.mark.parametrize("path", MISSIONS, ids=lambda p: p.stem)
def test_shipped_missions_validate(path):
    m = load_mission(path)
    assert m.n_agents >= 2
    assert m.dt_s > 0
    # The resolved form round-trips to the same mission.
    assert mission_from_data(m.to_data()) == m


def test_more_than_two_agents_is_shipped():
    assert any(load_mission(p).n_agents > 2 for p in MISSIONS)


def _set(data, path, value):
    keys = path.split(".")
    for k in keys[:-1]:
        data = data[int(k)] if k.isdigit() else data[k]
    last = keys[-1]
    if value is _DELETE:
        del data[last]
    elif last.isdigit():
        data[int(last)] = value
    else:
        data[last] = value


_DELETE = object()

# (id, mission, field path, new value, expected field path in the message, words in the message)
BAD = [
    ("unknown-key", "connectivity", "agentz", 1, "agentz", "unknown key"),
    (
        "unknown-nested-key",
        "connectivity",
        "constraints.collision.min_sep",
        0.3,
        "constraints.collision.min_sep",
        "unknown key",
    ),
    ("wrong-type", "connectivity", "rate_hz", "fast", "rate_hz", "must be a number"),
    ("out-of-range", "connectivity", "rate_hz", -5, "rate_hz", "must be >"),
    (
        "start-outside-boundary",
        "connectivity",
        "agents.0.start",
        [-2.5, 0.0, 0.0],
        "agents[0].start",
        "outside the workspace",
    ),
    (
        "goal-outside-boundary",
        "collision",
        "agents.1.goal",
        [0.0, 9.0],
        "agents[1].goal",
        "outside the workspace",
    ),
    (
        "start-in-obstacle",
        "obstacles",
        "agents.0.start",
        [-0.6, 0.45, 0.0],
        "agents[0].start",
        "inside its radius",
    ),
    (
        "goal-in-obstacle",
        "obstacles",
        "agents.1.goal",
        [0.6, -0.3],
        "agents[1].goal",
        "inside its radius",
    ),
    (
        "starts-in-collision",
        "connectivity",
        "agents.1.start",
        [-1.5, 0.3, 0.0],
        "agents[1].start",
        "below constraints.collision.min_separation_m",
    ),
    (
        "starts-disconnected",
        "connectivity",
        "agents.1.start",
        [1.5, -0.4, 0.0],
        "agents[1].start",
        "beyond constraints.connectivity.max_separation_m",
    ),
    ("duplicate-names", "connectivity", "agents.1.name", "cf1", "agents[1].name", "duplicate"),
    ("bounds-exclude-stop", "connectivity", "actions.v", [0.1, 0.5], "actions.v", "must contain 0"),
    (
        "pose-wrong-length",
        "connectivity",
        "agents.0.start",
        [1.0, 2.0],
        "agents[0].start",
        "3 numbers",
    ),
    ("missing-required", "connectivity", "agents", _DELETE, "agents", "is required"),
    (
        "unknown-layer",
        "connectivity",
        "safety.chain",
        [{"layer": "magic"}],
        "safety.chain[0].layer",
        "unknown layer",
    ),
    ("episodes-zero", "connectivity", "episodes.count", 0, "episodes.count", "must be >= 1"),
    (
        "min-above-max",
        "obstacles",
        "constraints.collision.min_separation_m",
        2.0,
        "constraints.collision.min_separation_m",
        "must be below",
    ),
    ("bool-not-number", "connectivity", "reward.c_n", True, "reward.c_n", "must be a number"),
    ("bad-enum", "connectivity", "policy.type", "greedy", "policy.type", "must be 'goto' or"),
]


@pytest.mark.parametrize("case", BAD, ids=[c[0] for c in BAD])
def test_bad_mission_gives_one_line_and_exit_2(case, tmp_path, capsys, monkeypatch):
    _, base, field, value, where, words = case
    data = mission_data(base)
    _set(data, field, value)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    monkeypatch.chdir(tmp_path)
    code = main(["fly", str(path), "--backend", "sim", "--runs-dir", str(tmp_path / "runs")])
    err = capsys.readouterr()
    assert code == 2
    lines = err.err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"flightlab: error: {path}: {where}: "), lines[0]
    assert words in lines[0]
    assert "Traceback" not in err.err
    assert err.out == ""
    assert not (tmp_path / "runs").exists()  # nothing was written
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.yaml"]


@pytest.mark.parametrize(
    "text,words",
    [
        ("name: x\nagents: [\n", "YAML syntax error at line"),
        ("- just\n- a list\n", "must hold a mapping"),
        ("", "must hold a mapping"),
    ],
    ids=["yaml-syntax", "top-level-list", "empty-file"],
)
def test_unreadable_mission_files(text, words, tmp_path, capsys):
    path = tmp_path / "m.yaml"
    path.write_text(text)
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0] and str(path) in err[0]


def test_missing_file(tmp_path, capsys):
    assert main(["fly", str(tmp_path / "nope.yaml")]) == 2
    err = capsys.readouterr().err
    assert "mission file not found" in err and "Traceback" not in err


def test_bad_mission_through_the_real_console_script(tmp_path):
    data = mission_data()
    data["rate_hz"] = "fast"
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "flightlab.cli",
            "fly",
            str(path),
            "--runs-dir",
            str(tmp_path / "r"),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0
    assert "rate_hz: must be a number" in proc.stderr
    assert not (tmp_path / "r").exists()


def test_bad_command_line_values_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["fly", str(ROOT / "missions/connectivity.yaml"), "--episodes", "0"])
    assert exc.value.code == 2
    assert "--episodes: must be at least 1" in capsys.readouterr().err


def test_config_error_carries_path():
    data = mission_data()
    data["workspace"] = {"x": [1.0, -1.0]}
    with pytest.raises(ConfigError) as exc:
        mission_from_data(data)
    assert exc.value.path == "workspace.x"


def test_pretraining_without_demonstrations_in_the_replay_is_rejected():
    data = mission_data()
    data["training"] = {"pretrain_updates": 100, "replay_demos": False}
    with pytest.raises(ConfigError, match="needs replay_demos: true") as exc:
        mission_from_data(data)
    assert exc.value.path == "training.pretrain_updates"
    data["training"] = {"replay_demos": False}
    data["td3"] = {"demo_bc": 1.0}
    with pytest.raises(ConfigError, match="needs training.replay_demos: true") as exc:
        mission_from_data(data)
    assert exc.value.path == "td3.demo_bc"


def test_resolved_mission_is_frozen():
    m = load_mission(Path(ROOT / "missions/connectivity.yaml"))
    with pytest.raises(AttributeError):
        m.rate_hz = 5.0  # type: ignore[misc]


def test_start_outside_the_cbf_safe_set_is_rejected(tmp_path, capsys):
    data = mission_data("obstacles")
    # 0.36 m from obstacle 0's centre: outside its keep-out radius (0.35) but facing it, so the
    # look-ahead point (0.05 m ahead) is inside the tightened barrier.
    data["agents"][0]["start"] = [-0.96, 0.4, 0.0]
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(data))
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    assert "violates the CBF's barrier obstacle:0-0" in err and len(err.strip().splitlines()) == 1


def test_latency_beyond_the_stale_limit_is_rejected():
    data = mission_data()
    data["sim"] = {"latency_s": 0.3}
    with pytest.raises(ConfigError, match="every tick would hold"):
        mission_from_data(data)


def test_a_reward_that_pays_for_loitering_is_refused(tmp_path, capsys):
    """r_goal below c_p / (delta (1 - gamma)) + c_t max_steps: arriving pays less than holding an
    agent just outside delta; the error gives the inequality and the smallest r_goal."""
    data = mission_data("connectivity")
    data["reward"]["r_goal"] = 100.0  # 0.3 / (0.2 * 0.01) + 0.1 * 300 = 180 needed
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(data))
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "reward.r_goal" in err[0] and "at least 180" in err[0], err
    data["reward"]["r_goal"] = 180.0
    mission_from_data(data)  # the bound itself is admissible
    data["episodes"]["max_steps"] = 400  # a longer budget costs more time: 190 now
    with pytest.raises(ConfigError, match="at least 190"):
        mission_from_data(data)
