"""The simulated plant flown through the mocap path (``flightlab fly --backend sim --mocap
zenoh``): the simulator's true poses are published over zenoh at the mocap rate, as a mocap
system would, and the loop's observations come back from zenoh through :class:`MocapSource`, with
its health checks; a rehearsal of a mocap flight without vehicles. Real time only.

Example::

    plant = MocapSimPlant.from_mission(mission, clock, endpoint="tcp/127.0.0.1:7448")
    with flight(plant):
        obs = plant.begin_episode(mission.starts)      # poses from zenoh
"""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import Any

import numpy as np

from drivers.mocap import MocapSource
from drivers.mocap_publish import PosePublisher
from drivers.sim import SimPlant
from flightlab.clock import Clock, MonotonicClock
from flightlab.errors import ConfigError
from flightlab.mission import Mission
from flightlab.plant import Observation, Plant
from flightlab.settings.mocap import DEFAULT_ENDPOINT


class MocapSimPlant(Plant):
    """A real-time :class:`SimPlant` whose truth goes out over zenoh and whose observations come
    back from it. ``endpoint``: where the publishing session listens and the source connects."""

    def __init__(self, mission: Mission, clock: Clock | None, endpoint: str | None) -> None:
        super().__init__(mission.n_agents, mission.actions.low, mission.actions.high)
        if mission.sim.mode != "realtime":
            raise ConfigError(
                "sim.mode", "the mocap rehearsal runs in real time; set sim.mode: realtime"
            )
        self.clock = clock or MonotonicClock()
        self.sim = SimPlant.from_mission(mission, clock=self.clock)
        cfg = mission.mocap
        ep = endpoint or (cfg.connect[0] if cfg.connect else DEFAULT_ENDPOINT)
        bodies = cfg.body_names(tuple(a.name for a in mission.agents))
        self.cfg = cfg
        self.publisher = PosePublisher(cfg, bodies, listen=[ep])
        self.source = MocapSource(cfg, bodies, self.clock, connect=[ep], listen=[])
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._offset_wall_s = time.time() - self.clock.now()  # plant clock -> Unix time

    @classmethod
    def from_mission(
        cls, mission: Mission, clock: Clock | None = None, endpoint: str | None = None
    ) -> MocapSimPlant:
        """The rehearsal plant for ``mission``."""
        return cls(mission, clock, endpoint)

    # -- the mocap system's thread ------------------------------------------------------------
    def _publish_loop(self) -> None:
        period = 1.0 / self.cfg.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                now = self.clock.now()
                x = self.sim.state_at(now)  # the present, as a mocap system measures it
            t = now + self._offset_wall_s
            poses = np.column_stack([x[:, :2], np.zeros(len(x)), x[:, 2]])
            self.publisher.publish(poses, t)
            next_t += period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    # -- lifecycle ----------------------------------------------------------------------------
    def _do_connect(self) -> None:
        try:
            self.sim.connect()
            self.publisher.open()
            self.source.open()
            self._thread = threading.Thread(
                target=self._publish_loop, name="mocap-sim", daemon=True
            )
            self._thread.start()
            self.source.wait_for_poses()
        except BaseException:
            self._close_all()
            raise

    def _do_arm(self) -> None:
        self.sim.arm()

    def _do_takeoff(self) -> None:
        self.sim.takeoff()

    def _do_begin_episode(self, starts: np.ndarray) -> Observation:
        with self._lock:  # the publishing thread reads the time and the state under it too
            self.sim.begin_episode(starts)
            # the first pose of the reset world; the wire has microseconds
            since = self.sim.sim_time_s + self._offset_wall_s - 1e-6
        self.source.rebase(since)  # the simulator put the agents at their starts
        self.source.wait_for_poses(since_wall_s=since)
        self.source.check_agreement(self.sim.true_state[:, :2])
        return self._do_observe()

    def _do_observe(self) -> Observation:
        with self._lock:
            inner = self.sim.observe()
        now = self.clock.now()
        state, stamp = self.source.latest()
        trusted, reports = self.source.status(now)
        h = inner.health
        health = dataclasses.replace(
            h,
            estimate_ok=h.estimate_ok & trusted & np.all(np.isfinite(state), axis=1),
            reports=h.reports + reports,
        )
        return Observation(now, state, np.minimum(stamp, now), health)

    def _do_command(self, action: np.ndarray) -> None:
        with self._lock:
            self.sim.command(action)

    def _do_land(self) -> None:
        with self._lock:
            self.sim.land()

    def _do_disarm(self) -> None:
        self.sim.disarm()

    def _do_emergency_stop(self, reason: str) -> None:
        with self._lock:
            self.sim.emergency_stop(reason)

    def stats(self) -> dict[str, Any]:
        """``{"mocap": {body: {...}}}``: what the loop's source received, used and dropped per
        body (:meth:`drivers.mocap.MocapSource.stats`), with the frames ``published``."""
        counts = self.source.stats()
        for body, sent in zip(counts, self.publisher.sent):
            counts[body]["published"] = sent
        return {"mocap": counts}

    def _do_close(self) -> None:
        self._close_all()

    def _close_all(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.source.stop()
        self.publisher.close()
        if self.sim.phase.value != "closed":
            self.sim.close()
