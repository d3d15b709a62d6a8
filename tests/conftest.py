"""Shared fixtures: missions built in code, small and deterministic."""

from __future__ import annotations

import copy
import math
import signal
from pathlib import Path
from typing import Any

import pytest
import yaml

from flightlab.mission import Mission, mission_from_data

ROOT = Path(__file__).resolve().parent.parent
MISSIONS = sorted((ROOT / "missions").glob("*.yaml"))


def _ignore(signum: int, frame: object) -> None:
    """A handler that does nothing (unlike SIG_IGN, a process started from here resets it)."""


def pytest_configure(config: pytest.Config) -> None:
    """A signal the suite was started ignoring (``nohup``: SIGHUP; a background job of a script:
    SIGINT) would be ignored by every process a test starts, as flightlab keeps an ignored
    signal ignored, and the tests that signal one would wait for nothing. Caught here by a handler
    that does nothing instead, the suite still ignores it and its processes start with the
    default."""
    for s in (signal.SIGINT, signal.SIGHUP):
        if signal.getsignal(s) is signal.SIG_IGN:
            signal.signal(s, _ignore)


def mission_data(name: str = "connectivity") -> dict[str, Any]:
    """The plain data of a shipped mission (a fresh copy to mutate)."""
    return copy.deepcopy(yaml.safe_load((ROOT / "missions" / f"{name}.yaml").read_text()))


def make_mission(name: str = "connectivity", **changes: Any) -> Mission:
    """A shipped mission with top-level keys replaced (validated)."""
    data = mission_data(name)
    data.update(changes)
    return mission_from_data(data)


def ring_data(n: int, radius_m: float = 1.6, **changes: Any) -> dict[str, Any]:
    """``n`` agents evenly on a circle about the origin, each facing its goal at the antipode:
    every straight path runs through the centre. swap4's constraints without connectivity (the
    circle's diameter is its longest separation); top-level keys replaced by ``changes``."""
    data = mission_data("swap4")
    agents = []
    for k in range(n):
        a = 2.0 * math.pi * k / n
        x, y = radius_m * math.cos(a), radius_m * math.sin(a)
        agents.append({"name": f"cf{k}", "start": [x, y, math.atan2(-y, -x)], "goal": [-x, -y]})
    data.update(
        name=f"ring{n}",
        description=f"{n} agents on a {radius_m} m circle fly to their antipodes.",
        agents=agents,
        episodes={"count": 1, "max_steps": 400},
    )
    data["constraints"]["connectivity"] = None
    data.update(changes)
    return data


@pytest.fixture
def mission() -> Mission:
    return make_mission()
