"""Expert demonstrations: recorded through the chain, saved, loaded, converted from runs."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.sim import SimPlant
from flightlab.cli import main
from flightlab.clock import ManualClock
from flightlab.demos import demos_from_runs, load_demos, record_demos
from flightlab.errors import DataError
from flightlab.mission import Episodes
from flightlab.policies import make_policy
from flightlab.runner import run_flight
from safety.chain import select_chain
from safety.constraints import SafeZone
from tests.conftest import ROOT, make_mission


def test_record_save_load_round_trip(tmp_path):
    m = make_mission("collision").replace(episodes=Episodes(3, 300))
    demos, result = record_demos(m, tmp_path / "run", seed=1)
    assert result.summary["success_rate"] == 1.0
    loaded = load_demos(tmp_path / "run" / "demos.npz")
    np.testing.assert_array_equal(loaded.states, demos.states)
    np.testing.assert_array_equal(loaded.actions, demos.actions)
    assert loaded.sources == ("expert:collision",)
    assert loaded.mission == demos.mission
    assert len(loaded) > 300
    # Every pair: state strictly inside Z, action within bounds.
    assert np.all(SafeZone(m.zone).flat_margins(loaded.states) > 0)
    assert np.all(loaded.actions >= m.actions.low) and np.all(loaded.actions <= m.actions.high)
    # Starts were perturbed: the three episodes begin at different states.
    firsts = loaded.states[loaded.step == 0]
    assert len(firsts) == 3 and len({tuple(np.round(f.ravel(), 9)) for f in firsts}) == 3
    # Seeded: the same seed gives the same demonstrations.
    again, _ = record_demos(m, tmp_path / "run2", seed=1)
    np.testing.assert_array_equal(again.states, demos.states)


def test_recorded_flights_keep_only_safe_pairs(tmp_path):
    m = select_chain(make_mission("collision").replace(episodes=Episodes(1, 300)), "none")
    clock = ManualClock()
    plant = SimPlant.from_mission(m, clock=clock)
    result = run_flight(m, plant, make_policy(m, "goto"), tmp_path / "r", clock=clock)
    assert result.summary["violations"]["collision"] > 0
    demos = demos_from_runs([tmp_path / "r"])
    assert 0 < len(demos) < result.summary["steps"]
    assert np.all(SafeZone(m.zone).flat_margins(demos.states) > 0)


def test_cli_demos_and_errors(tmp_path, capsys):
    code = main(
        [
            "demos",
            str(ROOT / "missions/connectivity.yaml"),
            "--episodes",
            "2",
            "--runs-dir",
            str(tmp_path / "runs"),
            "--out",
            str(tmp_path / "d.npz"),
        ]
    )
    assert code == 0
    assert "demonstration pairs" in capsys.readouterr().out
    assert len(load_demos(tmp_path / "d.npz")) > 100
    assert (
        main(["demos", "--from-run", str(tmp_path / "nope"), "--out", str(tmp_path / "x.npz")]) == 2
    )
    err = capsys.readouterr().err
    assert "no flight records here" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.npz").exists()
    assert main(["demos"]) == 2


def test_bad_demos_file(tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(bad, states=np.zeros((3, 2, 3)))
    with pytest.raises(DataError, match="not a flightlab demonstrations file"):
        load_demos(bad)
