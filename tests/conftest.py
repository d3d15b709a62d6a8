"""Shared fixtures: missions built in code, small and deterministic."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest
import yaml

from flightlab.mission import Mission, mission_from_data

ROOT = Path(__file__).resolve().parent.parent
MISSIONS = sorted((ROOT / "missions").glob("*.yaml"))


def mission_data(name: str = "connectivity") -> dict[str, Any]:
    """The plain data of a shipped mission (a fresh copy to mutate)."""
    return copy.deepcopy(yaml.safe_load((ROOT / "missions" / f"{name}.yaml").read_text()))


def make_mission(name: str = "connectivity", **changes: Any) -> Mission:
    """A shipped mission with top-level keys replaced (validated)."""
    data = mission_data(name)
    data.update(changes)
    return mission_from_data(data)


@pytest.fixture
def mission() -> Mission:
    return make_mission()
