"""The loop's seams: no backend imports, operator interrupts, holds."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from drivers.sim import SimPlant
from flightlab.clock import ManualClock
from flightlab.plant import Phase
from flightlab.policies import GoToGoal
from flightlab.records import load_records
from flightlab.runner import run_flight
from tests.conftest import ROOT, make_mission


def assert_imports_load_none(modules, banned):
    """Importing ``modules`` in a fresh interpreter loads none of ``banned``."""
    code = (
        f"import sys, {', '.join(modules)}; "
        f"bad = [m for m in {tuple(banned)!r} if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_loop_and_registry_import_no_backend():
    assert_imports_load_none(
        ("flightlab.loop", "flightlab.runner", "drivers"),
        ("drivers.sim", "cflib", "zenoh", "rerun", "torch"),
    )


def test_trainer_and_gym_env_import_no_backend():
    """They take their vectorised simulator from the registry (``drivers.create_vec_sim``)."""
    pytest.importorskip("gymnasium")
    assert_imports_load_none(
        ("flightlab.train", "flightlab.gym_env", "flightlab.rollout", "flightlab.task"),
        ("drivers.sim", "cflib", "zenoh", "rerun"),
    )


class InterruptAt(GoToGoal):
    def __init__(self, mission, tick):
        super().__init__(mission)
        self.tick, self.k = tick, 0

    def act(self, obs):
        self.k += 1
        if self.k == self.tick:
            raise KeyboardInterrupt
        return super().act(obs)


def test_operator_interrupt_lands_and_records(tmp_path):
    m = make_mission()
    clock = ManualClock()
    plant = SimPlant.from_mission(m, clock=clock)
    result = run_flight(m, plant, InterruptAt(m, 10), tmp_path / "r", clock=clock)
    assert result.outcome == "interrupted"
    assert plant.phase is Phase.CLOSED and not plant._locked.any()  # landed, not cut
    rec = load_records(tmp_path / "r")
    kinds = [e["kind"] for e in rec.events]
    assert kinds == ["takeoff", "interrupted", "landing"]
    assert len(rec.tick) == 9 and rec.episodes[0]["outcome"] == "interrupted"
    assert (tmp_path / "r" / "summary.json").exists()


def test_episodes_reset_to_start(tmp_path):
    m = make_mission(episodes={"count": 3, "max_steps": 20})
    clock = ManualClock()
    plant = SimPlant.from_mission(m, clock=clock)
    run_flight(m, plant, GoToGoal(m), tmp_path / "r", clock=clock)
    rec = load_records(tmp_path / "r")
    for ep in range(3):
        first = rec.state[(rec.episode == ep) & (rec.step == 0)][0]
        np.testing.assert_allclose(first, m.starts, atol=1e-12)
    assert [e["outcome"] for e in rec.episodes] == ["truncated"] * 3
    assert (rec.terminal == 2).sum() == 3
