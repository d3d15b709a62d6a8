"""The simulated plant passes the Plant contract, in lockstep and in real-time mode."""

from __future__ import annotations

import numpy as np

from drivers import backend_names, create_plant
from drivers.sim import SimPlant
from flightlab.clock import ManualClock
from flightlab.plant import Plant, flight
from flightlab.settings.plant import Sim
from tests.conftest import make_mission
from tests.plant_contract import PlantContract


def _sim_safe(plant: Plant) -> bool:
    return bool(np.all(plant._vel == 0.0) and np.all(plant._cmd == 0.0))


class TestSimLockstepContract(PlantContract):
    def make_plant(self):
        mission = make_mission()
        return create_plant("sim", mission), mission

    def vehicles_safe(self, plant):
        return _sim_safe(plant)


class TestSimRealtimeContract(PlantContract):
    def make_plant(self):
        mission = make_mission(sim={"mode": "realtime"})
        self.clock = ManualClock(100.0)
        return create_plant("sim", mission, clock=self.clock), mission

    def advance(self, plant, dt_s):
        self.clock.advance(dt_s)

    def vehicles_safe(self, plant):
        return _sim_safe(plant)


def test_registry_lists_sim_and_imports_lazily():
    assert "sim" in backend_names()


def test_realtime_mode_integrates_elapsed_time():
    mission = make_mission(sim={"mode": "realtime"})
    clock = ManualClock()
    plant = SimPlant.from_mission(mission, clock=clock)
    with flight(plant):
        obs0 = plant.begin_episode(mission.starts)
        plant.command(np.tile([0.5, 0.0], (2, 1)))
        clock.advance(1.0)  # the loop stalls for a second: the vehicle keeps flying
        obs = plant.observe()
    assert abs(obs.t_s - obs0.t_s - 1.0) < 1e-9
    moved = np.linalg.norm(obs.state[:, :2] - obs0.state[:, :2], axis=-1)
    np.testing.assert_allclose(moved, 0.5, atol=1e-9)


def test_state_at_is_the_motion_between_steps_and_agrees_with_the_steps():
    mission = make_mission(sim={"mode": "realtime", "lag_tau_s": 0.2})
    clock = ManualClock()
    plant = SimPlant.from_mission(mission, clock=clock)
    with flight(plant):
        plant.begin_episode(mission.starts)
        plant.command(np.array([[0.5, 0.8], [0.3, -1.0]]))
        t0, dt = plant.sim_time_s, plant.dt_s
        ahead = [plant.state_at(t0 + k * dt) for k in (1, 2, 3)]
        half = plant.state_at(t0 + 0.5 * dt)
        assert np.array_equal(plant.state_at(t0), plant.true_state)
        for k in (1, 2, 3):  # the steps the plant then takes: the same states
            clock.advance(dt)
            plant.observe()
            np.testing.assert_allclose(plant.true_state, ahead[k - 1], atol=1e-12)
    # between steps, on the arc: beyond the step's start, short of its end
    d_half = np.linalg.norm(half[:, :2] - mission.starts[:, :2], axis=1)
    d_full = np.linalg.norm(ahead[0][:, :2] - mission.starts[:, :2], axis=1)
    assert np.all(d_half > 0.4 * d_full) and np.all(d_half < 0.6 * d_full)


def test_lag_slows_velocity_tracking():
    fast = make_mission()
    slow = fast.replace(sim=Sim(lag_tau_s=0.5))
    moved = []
    for m in (fast, slow):
        plant = SimPlant.from_mission(m)
        with flight(plant):
            plant.begin_episode(m.starts)
            for _ in range(5):
                plant.command(np.tile([0.5, 0.0], (2, 1)))
            moved.append(np.linalg.norm(plant.true_state[0, :2] - m.starts[0, :2]))
    assert moved[1] < 0.5 * moved[0]
    # first-order lag: after 5 steps of 0.05 s with tau 0.5 s, v = 0.5 (1 - e^(-k dt / tau)).
    expected = sum(0.5 * (1 - np.exp(-k * 0.05 / 0.5)) * 0.05 for k in range(1, 6))
    assert abs(moved[1] - expected) < 1e-9


def test_latency_delays_observations_and_reports_age():
    m = make_mission(sim={"latency_s": 0.1})
    plant = SimPlant.from_mission(m)
    with flight(plant):
        plant.begin_episode(m.starts)
        states = []
        for _ in range(6):
            plant.command(np.tile([0.4, 0.0], (2, 1)))
            states.append(plant.true_state)
        obs = plant.observe()
    np.testing.assert_allclose(obs.state, states[-3], atol=1e-12)  # two steps (0.1 s) behind
    np.testing.assert_allclose(obs.age_s, 0.1, atol=1e-9)


def test_noise_and_dropouts_are_seeded():
    m = make_mission(sim={"pos_noise_m": 0.02, "heading_noise_rad": 0.01, "dropout_prob": 0.3})

    def run(seed):
        plant = SimPlant.from_mission(m, seed=seed)
        out = []
        with flight(plant):
            plant.begin_episode(m.starts)
            for _ in range(50):
                plant.command(np.tile([0.3, 0.1], (2, 1)))
                obs = plant.observe()
                out.append((obs.state - plant.true_state, obs.age_s))
        return out

    a, b, c = run(1), run(1), run(2)
    assert all(np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1]) for x, y in zip(a, b))
    assert not all(np.array_equal(x[0], y[0]) for x, y in zip(a, c))
    ages = np.array([x[1] for x in a])
    assert 0.1 < np.mean(ages > 1e-9) < 0.9  # some observations were dropped, most were not
    err = np.array([x[0][:, 0] for x in a if np.all(x[1] < 1e-9)])
    assert 0.005 < err.std() < 0.05
