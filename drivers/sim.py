"""The simulated plant: N unicycles integrated at the mission's rate, seeded and deterministic.

Two paths share the one dynamics model of :mod:`flightlab.dynamics`:

* :class:`SimPlant` is a :class:`~flightlab.plant.Plant` for the control loop. It steps each agent
  with the scalar reference integrator and adds the fidelity knobs of the mission's ``sim``
  section (all off by default): first-order lag of the velocity tracking, position and heading
  noise, observation latency and dropouts, and the fault knobs (link loss, frozen state, battery
  drain). ``lockstep`` mode steps once per command, as fast as the loop runs; ``realtime`` mode
  integrates whatever time has passed on the injected clock, like a vehicle that keeps flying
  while the loop computes.
* :class:`VecSim` steps many environments at once with numpy, for training. It has the lag and
  the noise knobs, not the latency, dropout or fault knobs; it is tested against ``SimPlant``.

Example::

    plant = SimPlant.from_mission(mission)
    with flight(plant):
        obs = plant.begin_episode(mission.starts)
        plant.command(np.array([[0.3, 0.0], [0.3, 0.0]]))
"""

from __future__ import annotations

import collections
import math

import numpy as np

from flightlab import dynamics
from flightlab.clock import Clock, MonotonicClock
from flightlab.mission import Mission
from flightlab.plant import Health, Observation, Plant
from flightlab.settings.plant import Sim


def _lag_gain(dt_s: float, tau_s: float) -> float:
    """Exact discretisation of ``v' = (v_cmd - v) / tau`` over one step: the fraction tracked."""
    return 1.0 if tau_s <= 0.0 else 1.0 - math.exp(-dt_s / tau_s)


class SimPlant(Plant):
    """Simulated unicycles behind the :class:`Plant` interface."""

    def __init__(
        self,
        n_agents: int,
        low: np.ndarray,
        high: np.ndarray,
        dt_s: float,
        sim: Sim | None = None,
        seed: int = 0,
        clock: Clock | None = None,
    ) -> None:
        super().__init__(n_agents, low, high)
        self.dt_s = float(dt_s)
        self.cfg = sim or Sim()
        self._rng = np.random.default_rng(seed)
        self._clock = clock or MonotonicClock()
        self._realtime = self.cfg.mode == "realtime"
        self._lag = _lag_gain(self.dt_s, self.cfg.lag_tau_s)
        self._latency_steps = int(round(self.cfg.latency_s / self.dt_s))
        n = n_agents
        self._x = np.zeros((n, 3))
        self._vel = np.zeros((n, 2))
        self._cmd = np.zeros((n, 2))
        self._t = 0.0
        self._t0 = 0.0
        self._flight_s = 0.0
        self._obs_state = np.zeros((n, 3))
        self._obs_stamp = np.zeros(n)
        self._history: collections.deque[tuple[float, np.ndarray]] = collections.deque(
            maxlen=self._latency_steps + 1
        )
        self._locked = np.zeros(n, bool)

    @classmethod
    def from_mission(
        cls, mission: Mission, clock: Clock | None = None, seed: int | None = None
    ) -> SimPlant:
        """A simulated plant for ``mission`` (seeded by the mission unless ``seed`` is given)."""
        return cls(
            mission.n_agents,
            mission.actions.low,
            mission.actions.high,
            mission.dt_s,
            mission.sim,
            mission.seed if seed is None else seed,
            clock,
        )

    # -- introspection for tests and benchmarks ----------------------------------------------
    @property
    def true_state(self) -> np.ndarray:
        """The true (noise-free, current) state ``(N, 3)``: a copy."""
        return self._x.copy()

    @property
    def sim_time_s(self) -> float:
        """Simulated time, s."""
        return self._t

    def state_at(self, t_s: float) -> np.ndarray:
        """The true state ``(N, 3)`` at plant time ``t_s`` (from :attr:`sim_time_s` on), as the
        vehicles move between the simulator's steps: the whole steps that :meth:`observe` would
        take, then the exact arc of the next step's velocity for the rest. Advances nothing; what
        a motion-capture system sees of a real-time sim (:mod:`drivers.mocap_sim`)."""
        x = self._x.copy()
        vel, cmd = self._vel.copy(), self._cmd.copy()
        vel[self._locked] = 0.0
        cmd[self._locked] = 0.0
        rest = t_s - self._t
        while rest > 1e-12 and (vel.any() or cmd.any()):
            h = min(self.dt_s, rest)
            v = vel + self._lag * (cmd - vel)
            for i in range(self.n_agents):
                x[i] = dynamics.step_reference(*x[i], *v[i], h)
            vel, rest = v, rest - h
        return x

    # -- lifecycle hooks ---------------------------------------------------------------------
    def _do_connect(self) -> None:
        self._t = self._clock.now() if self._realtime else 0.0
        self._t0 = self._t

    def _do_arm(self) -> None:
        self._locked[:] = False

    def _do_takeoff(self) -> None:
        pass

    def _do_begin_episode(self, starts: np.ndarray) -> Observation:
        if self._realtime:
            self._t = self._clock.now()
        self._x = starts.copy()
        self._x[:, 2] = dynamics.wrap_angle(self._x[:, 2])
        self._vel[:] = 0.0
        self._cmd[:] = 0.0
        self._history.clear()
        self._history.append((self._t, self._x.copy()))
        self._obs_state = self._x.copy()
        self._obs_stamp = np.full(self.n_agents, self._t)
        return self._observation()

    def _do_observe(self) -> Observation:
        if self._realtime:
            self._advance_to(self._clock.now())
        return self._observation()

    def _do_command(self, action: np.ndarray) -> None:
        if self._realtime:
            self._advance_to(self._clock.now())
            self._cmd = action.copy()
        else:
            self._cmd = action.copy()
            self._step()

    def _do_land(self) -> None:
        self._cmd[:] = 0.0
        self._vel[:] = 0.0

    def _do_disarm(self) -> None:
        pass

    def _do_emergency_stop(self, reason: str) -> None:
        self._cmd[:] = 0.0
        self._vel[:] = 0.0
        self._locked[:] = True

    def _do_close(self) -> None:
        pass

    # -- physics -----------------------------------------------------------------------------
    def _advance_to(self, t_s: float) -> None:
        while self._t + self.dt_s <= t_s + 1e-12:
            self._step()

    def _step(self) -> None:
        """One step of ``dt_s``: lag, integrate (scalar reference path), then observations."""
        if self._locked.any():
            self._cmd[self._locked] = 0.0
            self._vel[self._locked] = 0.0
        self._vel += self._lag * (self._cmd - self._vel)
        for i in range(self.n_agents):
            x, y, th = self._x[i]
            v, w = self._vel[i]
            self._x[i] = dynamics.step_reference(x, y, th, v, w, self.dt_s)
        self._t += self.dt_s
        self._flight_s += self.dt_s
        self._history.append((self._t, self._x.copy()))
        self._refresh_observations()

    def _refresh_observations(self) -> None:
        cfg = self.cfg
        t_meas, x_meas = self._history[0]
        f = cfg.faults
        since = self._t - self._t0
        for i in range(self.n_agents):
            if i == f.agent and (
                (f.link_lost_at_s is not None and since >= f.link_lost_at_s)
                or (f.state_frozen_at_s is not None and since >= f.state_frozen_at_s)
            ):
                continue
            if cfg.dropout_prob > 0.0 and self._rng.random() < cfg.dropout_prob:
                continue
            s = x_meas[i].copy()
            if cfg.pos_noise_m > 0.0:
                s[:2] += self._rng.normal(0.0, cfg.pos_noise_m, 2)
            if cfg.heading_noise_rad > 0.0:
                s[2] = dynamics.wrap_angle(s[2] + self._rng.normal(0.0, cfg.heading_noise_rad))
            self._obs_state[i] = s
            self._obs_stamp[i] = t_meas

    def _observation(self) -> Observation:
        n = self.n_agents
        f = self.cfg.faults
        health = Health.nominal(n, f.battery_start_v - f.battery_drain_v_per_s * self._flight_s)
        since = self._t - self._t0
        if f.link_lost_at_s is not None and since >= f.link_lost_at_s:
            health.link_ok[f.agent] = False
            health.link_quality[f.agent] = 0.0
        health.locked[:] = self._locked
        return Observation(self._t, self._obs_state.copy(), self._obs_stamp.copy(), health)


class VecSim:
    """Many simulated missions stepped at once: states ``(E, N, 3)``, actions ``(E, N, 2)``.

    Lag and observation noise follow the mission's ``sim`` section; latency, dropouts and faults
    belong to :class:`SimPlant` only.
    """

    def __init__(self, mission: Mission, n_envs: int, seed: int = 0) -> None:
        self.mission = mission
        self.n_envs = int(n_envs)
        self.dt_s = mission.dt_s
        self._low = mission.actions.low
        self._high = mission.actions.high
        self._lag = _lag_gain(self.dt_s, mission.sim.lag_tau_s)
        self._rng = np.random.default_rng(seed)
        shape = (self.n_envs, mission.n_agents)
        self.state = np.zeros(shape + (3,))
        self.vel = np.zeros(shape + (2,))

    def reset(self, starts: np.ndarray | None = None, mask: np.ndarray | None = None) -> np.ndarray:
        """Put environments (all, or those where ``mask`` is true) at ``starts`` ((N,3) or (E,N,3))."""
        starts = self.mission.starts if starts is None else np.asarray(starts, dtype=float)
        starts = np.broadcast_to(starts, self.state.shape)
        m = np.ones(self.n_envs, bool) if mask is None else np.asarray(mask, bool)
        self.state[m] = starts[m]
        self.state[m, :, 2] = dynamics.wrap_angle(self.state[m, :, 2])
        self.vel[m] = 0.0
        return self.observe()

    def step(self, action: np.ndarray) -> np.ndarray:
        """Clip, lag and integrate one step for every environment; returns the observation."""
        u = np.clip(np.asarray(action, dtype=float), self._low, self._high)
        self.vel += self._lag * (u - self.vel)
        self.state = dynamics.step(self.state, self.vel, self.dt_s)
        return self.observe()

    def observe(self) -> np.ndarray:
        """The observed states ``(E, N, 3)``, with the configured noise."""
        cfg = self.mission.sim
        if cfg.pos_noise_m <= 0.0 and cfg.heading_noise_rad <= 0.0:
            return self.state.copy()
        obs = self.state.copy()
        obs[..., :2] += self._rng.normal(0.0, cfg.pos_noise_m, obs[..., :2].shape)
        obs[..., 2] = dynamics.wrap_angle(
            obs[..., 2] + self._rng.normal(0.0, cfg.heading_noise_rad, obs[..., 2].shape)
        )
        return obs
