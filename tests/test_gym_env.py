"""The gymnasium environment passes gymnasium's own checker and keeps the chain inside."""

from __future__ import annotations

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from flightlab.gym_env import FlightlabEnv  # noqa: E402
from tests.conftest import make_mission  # noqa: E402


@pytest.mark.parametrize("chain", ["none", "cbf+shield"])
def test_gymnasium_checker(chain):
    env = FlightlabEnv(make_mission("obstacles"), chain=chain)
    check_env(env, skip_render_check=True)


def test_chain_filters_inside_the_env():
    env = FlightlabEnv(make_mission("collision"), chain="cbf+shield")
    obs, _ = env.reset(seed=0)
    violations = 0.0
    for _ in range(200):
        obs, r, term, trunc, info = env.step(np.ones(4, np.float32))  # full speed, turning
        violations += sum(info["violations"].values())
        if term or trunc:
            break
    assert violations == 0.0
    assert obs.shape == env.observation_space.shape
