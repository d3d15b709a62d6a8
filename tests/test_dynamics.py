"""The one dynamics model: vectorised step vs scalar reference, and VecSim vs SimPlant."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.sim import SimPlant, VecSim
from flightlab import dynamics
from flightlab.plant import flight
from tests.conftest import make_mission


def test_vectorised_step_matches_scalar_reference():
    rng = np.random.default_rng(1)
    x = rng.uniform(-2, 2, (500, 3))
    u = np.column_stack([rng.uniform(-0.5, 0.5, 500), rng.uniform(-2, 2, 500)])
    u[:50, 1] = 0.0  # straight lines
    u[50:100, 1] = 1e-8  # nearly straight: the series branch
    out = dynamics.step(x, u, 0.05)
    ref = np.array([dynamics.step_reference(*xi, *ui, 0.05) for xi, ui in zip(x, u)])
    np.testing.assert_allclose(out, ref, atol=1e-12, rtol=0)


def test_step_agrees_with_continuous_model():
    # For a small dt the exact step equals an Euler step of f + g u to first order.
    rng = np.random.default_rng(2)
    x = rng.uniform(-1, 1, (20, 2, 3))
    u = rng.uniform(-1, 1, (20, 2, 2))
    dt = 1e-6
    fd = (dynamics.step(x, u, dt) - x) / dt
    np.testing.assert_allclose(fd, dynamics.xdot(x, u), atol=1e-5)


def test_arc_closes_after_full_turn():
    x = np.array([0.3, -0.2, 0.7])
    u = np.array([0.5, np.pi])  # a full circle in 2 s
    for _ in range(40):
        x = dynamics.step(x, u, 0.05)
    np.testing.assert_allclose(x, [0.3, -0.2, 0.7], atol=1e-9)


@pytest.mark.parametrize("lag", [0.0, 0.15])
def test_vecsim_matches_plain_simplant(lag):
    mission = make_mission("swap4")
    mission = mission.replace(sim=mission.sim.__class__(lag_tau_s=lag))
    n_envs = 5
    rng = np.random.default_rng(3)
    starts = mission.starts + rng.normal(0, 0.05, (n_envs, mission.n_agents, 3))
    actions = rng.uniform(-1, 1, (60, n_envs, mission.n_agents, 2)) * [0.8, 2.0]
    vec = VecSim(mission, n_envs)
    vec.reset(starts)
    for a in actions:
        vec.step(a)
    for e in range(n_envs):
        plant = SimPlant.from_mission(mission)
        with flight(plant):
            plant.begin_episode(starts[e])
            for a in actions:
                plant.command(a[e])
            np.testing.assert_allclose(plant.true_state, vec.state[e], atol=1e-12, rtol=0)


def test_vecsim_partial_reset_and_clipping():
    mission = make_mission()
    vec = VecSim(mission, 3)
    vec.reset()
    vec.step(np.full((3, 2, 2), 10.0))  # far beyond the bounds
    moved = np.linalg.norm(vec.state[..., :2] - mission.starts[:, :2], axis=-1)
    assert np.all(moved <= mission.actions.v[1] * mission.dt_s + 1e-12)
    vec.reset(mask=np.array([True, False, False]))
    np.testing.assert_allclose(vec.state[0], mission.starts, atol=1e-12)
    assert not np.allclose(vec.state[1], mission.starts)


def test_rollout_equals_repeated_steps():
    rng = np.random.default_rng(5)
    x = rng.uniform(-1, 1, (7, 3, 3))
    u = rng.uniform(-1, 1, (7, 3, 2))
    u[0, :, 1] = 0.0
    states = dynamics.rollout(x, u, 0.05, 12)
    assert states.shape == (12, 7, 3, 3)
    ref = x
    for k in range(12):
        ref = dynamics.step(ref, u, 0.05)
        np.testing.assert_allclose(states[k], ref, atol=1e-12, rtol=0)


def test_lie_derivatives_equal_the_products_with_f_and_g():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(5, 4, 3))  # 5 environments of 4 agents
    dh = rng.normal(size=(5, 7, 4, 3))  # 7 rows
    lf, lg = dynamics.lie_derivatives(dh, x)
    np.testing.assert_allclose(lg, np.einsum("emnk,enkj->emnj", dh, dynamics.g(x)), atol=1e-14)
    np.testing.assert_allclose(lf, np.einsum("emnk,enk->em", dh, dynamics.f(x)), atol=1e-14)
    lf1, lg1 = dynamics.lie_derivatives(dh[0], x[0])  # one environment
    np.testing.assert_allclose(lg1, lg[0], atol=1e-14)
    assert lf1.shape == (7,)
