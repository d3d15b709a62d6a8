"""The contract every ``Plant`` backend must pass.

A backend's test module subclasses :class:`PlantContract` and implements :meth:`make_plant`,
:meth:`advance` (let plant time pass between commands) and :meth:`vehicles_safe` (are the vehicles
down or stopped). The hardware checklist reuses these checks against real vehicles.
"""

from __future__ import annotations

import numpy as np
import pytest

from flightlab.errors import PlantError
from flightlab.mission import Mission
from flightlab.plant import Phase, Plant, flight


class PlantContract:
    def make_plant(self) -> tuple[Plant, Mission]:
        raise NotImplementedError

    def advance(self, plant: Plant, dt_s: float) -> None:
        """Let ``dt_s`` of plant time pass (no-op for a lockstep plant)."""

    def vehicles_safe(self, plant: Plant) -> bool:
        raise NotImplementedError

    # -- lifecycle -----------------------------------------------------------------------------
    def test_lifecycle_order_is_enforced(self):
        plant, mission = self.make_plant()
        zero = np.zeros((mission.n_agents, 2))
        assert plant.phase is Phase.IDLE
        for call in (plant.observe, plant.arm, plant.takeoff, plant.land):
            with pytest.raises(PlantError, match="needs the plant"):
                call()
        with pytest.raises(PlantError):
            plant.command(zero)
        plant.connect()
        plant.observe()  # telemetry may stream before flight
        with pytest.raises(PlantError):
            plant.takeoff()
        plant.arm()
        with pytest.raises(PlantError):
            plant.command(zero)
        plant.takeoff()
        assert plant.phase is Phase.FLYING
        plant.begin_episode(mission.starts)
        plant.command(zero)
        plant.land()
        with pytest.raises(PlantError):
            plant.command(zero)
        plant.disarm()
        plant.close()
        assert plant.phase is Phase.CLOSED
        with pytest.raises(PlantError):
            plant.connect()
        plant.close()  # idempotent

    def test_flight_scope_lands_and_closes(self):
        plant, mission = self.make_plant()
        with flight(plant):
            plant.begin_episode(mission.starts)
            plant.command(np.tile(mission.actions.high, (mission.n_agents, 1)))
        assert plant.phase is Phase.CLOSED
        assert self.vehicles_safe(plant)

    # -- observations --------------------------------------------------------------------------
    def test_observations_are_timestamped_and_monotonic(self):
        plant, mission = self.make_plant()
        with flight(plant):
            obs = plant.begin_episode(mission.starts)
            assert obs.state.shape == (mission.n_agents, 3)
            assert obs.stamp_s.shape == (mission.n_agents,)
            np.testing.assert_allclose(obs.state[:, :2], mission.starts[:, :2], atol=0.05)
            t_start = obs.t_s
            last_t, last_stamp = obs.t_s, obs.stamp_s
            for _ in range(20):
                plant.command(np.tile([0.2, 0.3], (mission.n_agents, 1)))
                self.advance(plant, mission.dt_s)
                obs = plant.observe()
                assert obs.t_s >= last_t
                assert np.all(obs.stamp_s >= last_stamp)
                assert np.all(obs.age_s >= 0.0)
                assert obs.health.link_ok.shape == (mission.n_agents,)
                last_t, last_stamp = obs.t_s, obs.stamp_s
            assert obs.t_s > t_start

    # -- commands ------------------------------------------------------------------------------
    def test_commands_never_exceed_bounds(self):
        plant, mission = self.make_plant()
        steps = 10
        with flight(plant):
            obs0 = plant.begin_episode(mission.starts)
            for _ in range(steps):
                plant.command(np.full((mission.n_agents, 2), 100.0))
                self.advance(plant, mission.dt_s)
            obs = plant.observe()
            moved = np.linalg.norm(obs.state[:, :2] - obs0.state[:, :2], axis=-1)
            elapsed = obs.t_s - obs0.t_s
            assert elapsed > 0
            assert np.all(moved <= mission.actions.v[1] * elapsed + 1e-9)

    def test_malformed_commands_are_rejected(self):
        plant, mission = self.make_plant()
        with flight(plant):
            plant.begin_episode(mission.starts)
            with pytest.raises(PlantError, match="shape"):
                plant.command(np.zeros((mission.n_agents + 1, 2)))
            bad = np.zeros((mission.n_agents, 2))
            bad[0, 0] = np.nan
            with pytest.raises(PlantError, match="finite"):
                plant.command(bad)

    # -- the emergency path --------------------------------------------------------------------
    def test_exception_in_flight_brings_vehicles_to_safe_state(self):
        plant, mission = self.make_plant()
        with pytest.raises(RuntimeError, match="boom"):
            with flight(plant):
                plant.begin_episode(mission.starts)
                plant.command(np.tile(mission.actions.high, (mission.n_agents, 1)))
                raise RuntimeError("boom")
        assert plant.phase is Phase.CLOSED
        assert self.vehicles_safe(plant)

    def test_failed_landing_falls_back_to_emergency_stop(self, monkeypatch):
        plant, mission = self.make_plant()
        stopped = []

        def broken_land() -> None:
            raise PlantError("landing failed")

        real_stop = plant._do_emergency_stop
        monkeypatch.setattr(plant, "_do_land", broken_land)
        monkeypatch.setattr(
            plant, "_do_emergency_stop", lambda reason: (stopped.append(reason), real_stop(reason))
        )
        with pytest.raises(RuntimeError):
            with flight(plant):
                plant.begin_episode(mission.starts)
                raise RuntimeError("fail mid-flight")
        assert stopped, "the emergency stop was not used after the landing failed"
        assert self.vehicles_safe(plant)

    def test_emergency_stop_is_final(self):
        plant, mission = self.make_plant()
        plant.connect()
        plant.arm()
        plant.takeoff()
        plant.begin_episode(mission.starts)
        plant.emergency_stop("test")
        assert plant.phase is Phase.STOPPED
        with pytest.raises(PlantError):
            plant.command(np.zeros((mission.n_agents, 2)))
        plant.emergency_stop("again")  # idempotent
        plant.close()
        assert self.vehicles_safe(plant)
