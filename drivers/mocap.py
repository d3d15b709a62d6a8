"""Poses from a motion-capture system over eclipse-zenoh: a :class:`StateSource` for the
Crazyflie plant (and the simulated plant's rehearsal, :mod:`drivers.mocap_sim`).

One subscriber per rigid body on the mission's ``mocap.key`` (``mocap/{body}/pose``), each payload
a version-1 pose (:mod:`drivers.mocap_payload`). For every pose that arrives:

* it is decoded (another version or length is dropped, counted and reported once);
* its measurement time (the payload's own timestamp, Unix time) is mapped onto the plant clock
  through the host's wall clock, so the state's age is the pose's age, transport included (the
  mocap system's clock must be synchronised with the host's: chrony or PTP);
* its health is kept (:mod:`drivers.mocap_health`: rate, jitter, jumps);
* with ``mocap.forward``, it is sent to its Crazyflie as an external pose (cflib's
  ``extpos.send_extpose``, position and quaternion, as crazyswarm2 does), at the mocap rate, so
  the vehicle's own estimator and high-level commander fly on mocap too.

Before take-off (in :meth:`MocapSource.start`) every body must have sent a pose, and each must
agree with its own vehicle's estimate within ``mocap.agree_tolerance_m``; a body that sits where
another vehicle is refuses the flight with a line naming both. Forwarding begins only after this
check, so that a swapped body cannot pull a vehicle's estimator onto another vehicle.

Example::

    source = MocapSource.from_mission(mission, clock)
    plant = CrazyfliePlant.from_mission(mission, uris=uris, state_source=source)
    with flight(plant):           # connect opens the session; close undeclares and closes it
        ...
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from drivers.mocap_health import BodyHealth
from drivers.mocap_payload import PayloadError, Pose, decode
from drivers.zenoh_session import close_all, open_session
from flightlab.clock import Clock, MonotonicClock
from flightlab.errors import PlantError
from flightlab.mission import Mission
from flightlab.plant import HealthReport
from flightlab.settings.mocap import Mocap

if TYPE_CHECKING:
    import zenoh

    from drivers.cf_integrity import EstimateIntegrity
    from drivers.cf_state import LinkedPlant

#: ``forward(pose, t_s)`` for one agent: sends the pose, measured at ``t_s`` (plant clock, s), to
#: its vehicle.
Forward = Callable[[Pose, float], None]


def agreement_problem(
    bodies: Sequence[str], mocap_xy: np.ndarray, own_xy: np.ndarray, tolerance_m: float
) -> str:
    """Why the mocap positions ``(N, 2)`` disagree with the vehicles' own ``(N, 2)`` (empty if
    every body is within ``tolerance_m`` of its own vehicle): names both bodies of a swap."""
    d = np.linalg.norm(mocap_xy[:, None, :] - own_xy[None, :, :], axis=-1)  # d[i, j]: body i, own j
    for i, body in enumerate(bodies):
        if d[i, i] <= tolerance_m:
            continue
        j = int(np.argmin(d[i]))
        if j != i and d[i, j] <= tolerance_m:
            return (
                f"mocap body {body} is {d[i, i]:.2f} m from its vehicle's own estimate and "
                f"{d[i, j]:.2f} m from {bodies[j]}'s: bodies {body} and {bodies[j]} look swapped "
                "or mislabelled; fix the rigid-body names (mocap.bodies) before flying"
            )
        return (
            f"mocap body {body} is {d[i, i]:.2f} m from its vehicle's own estimate (tolerance "
            f"{tolerance_m:g} m, mocap.agree_tolerance_m); check that body {body} is the "
            "vehicle's rigid body, that it is tracked, and the vehicle's initial position"
        )
    return ""


class MocapSource:
    """Poses of N rigid bodies from zenoh (see the module docstring).

    ``bodies``: each agent's rigid-body name, in agent order. ``connect``/``listen`` override
    the config's endpoints. ``clock`` is the plant clock; ``wall`` the host's Unix clock (s),
    against which the poses' timestamps are read. Nothing is opened until :meth:`open`.
    """

    def __init__(
        self,
        config: Mocap,
        bodies: Sequence[str],
        clock: Clock | None = None,
        *,
        connect: Sequence[str] | None = None,
        listen: Sequence[str] | None = None,
        wall: Callable[[], float] = time.time,
    ) -> None:
        self.cfg = config
        self.bodies = list(bodies)
        self.clock = clock or MonotonicClock()
        self.wall = wall
        self.connect = list(config.connect if connect is None else connect)
        self.listen = list(config.listen if listen is None else listen)
        n = len(self.bodies)
        self.lock = threading.Lock()
        self.health = [BodyHealth(b, i, config) for i, b in enumerate(self.bodies)]
        self._state = np.full((n, 3), np.nan)
        self._stamp = np.full(n, -np.inf)
        self._pose: list[Pose | None] = [None] * n
        self._forward: list[Forward | None] = [None] * n
        #: Poses forwarded to each vehicle.
        self.forwarded = [0] * n
        #: Plant-clock times a pose arrived at minus its measurement time (transport), s.
        self.latency_s: list[float] = []
        self._keep_latency = False
        self._session: zenoh.Session | None = None
        self._subs: list = []

    @classmethod
    def from_mission(
        cls, mission: Mission, clock: Clock | None = None, endpoint: str | None = None
    ) -> MocapSource:
        """A source for ``mission``'s agents (``endpoint``: connect there instead)."""
        bodies = mission.mocap.body_names(tuple(a.name for a in mission.agents))
        connect = [endpoint] if endpoint else None
        return cls(mission.mocap, bodies, clock, connect=connect)

    # -- lifecycle ----------------------------------------------------------------------------
    def open(self) -> None:
        """Open the session and one subscriber per body (poses start arriving)."""
        if self._session is not None:
            return
        self._session = open_session(self.cfg.mode, self.connect, self.listen)
        try:
            for i, body in enumerate(self.bodies):
                key = self.cfg.key_of(body)
                self._subs.append(
                    self._session.declare_subscriber(key, lambda s, i=i: self._on_sample(i, s))
                )
        except BaseException:
            self.stop()
            raise

    def start(self, plant: LinkedPlant) -> None:
        """For the Crazyflie plant (its links connected): open, wait for every body's first
        pose, check each against its vehicle's own estimate, then forward poses to the
        vehicles. :class:`PlantError` on a missing or disagreeing body."""
        self.open()
        try:
            self.wait_for_poses()
            own = np.array([plant.fleet.telemetry(lk)[0][:2] for lk in plant.links], float)
            self.check_agreement(own)
            if self.cfg.forward:
                for lk in plant.links:
                    send = _extpose_sender(lk.cf, plant.integrity[lk.index])
                    self.set_forward(lk.index, send)
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        """Undeclare every subscriber and close the session (idempotent)."""
        with self.lock:
            self._forward = [None] * len(self.bodies)
        subs, self._subs = self._subs, []
        session, self._session = self._session, None
        close_all(subs, session)

    # -- before take-off ----------------------------------------------------------------------
    def wait_for_poses(self, since_wall_s: float = -math.inf) -> None:
        """Block until every body has a pose measured after ``since_wall_s`` (Unix s), up to
        ``mocap.first_pose_timeout_s``; :class:`PlantError` naming the silent bodies."""
        timeout = self.cfg.first_pose_timeout_s
        deadline = self.clock.now() + timeout
        while True:
            with self.lock:
                missing = [
                    b for b, p in zip(self.bodies, self._pose) if p is None or p.t_s < since_wall_s
                ]
            if not missing:
                return
            if self.clock.now() >= deadline:
                keys = ", ".join(self.cfg.key_of(b) for b in missing)
                where = ", ".join(self.connect or self.listen) or "tcp/127.0.0.1:7447"
                raise PlantError(
                    f"no mocap pose for body {', '.join(missing)} within {timeout:g} s (keys "
                    f"{keys} on {where}); check that the publisher runs, the endpoint "
                    "(--mocap zenoh:ENDPOINT) and the rigid-body names (mocap.bodies)"
                )
            self.clock.sleep_until(self.clock.now() + 0.01)

    def check_agreement(self, own_xy: np.ndarray) -> None:
        """:class:`PlantError` if a body disagrees with its vehicle's own estimate ``(N, 2)``."""
        state, _ = self.latest()
        problem = agreement_problem(
            self.bodies, state[:, :2], np.asarray(own_xy, float), self.cfg.agree_tolerance_m
        )
        if problem:
            raise PlantError(f"take-off refused: {problem}")

    def set_forward(self, agent: int, forward: Forward | None) -> None:
        """Send every pose of ``agent``'s body to ``forward`` from now on (None: stop)."""
        with self.lock:
            self._forward[agent] = forward

    def rebase(self, since_wall_s: float = -math.inf) -> None:
        """The vehicles were moved on purpose at ``since_wall_s`` (Unix s; a simulator's reset):
        restart the jump checks, and use no pose measured before then."""
        with self.lock:
            for h in self.health:
                h.rebase(since_wall_s)

    # -- every tick ---------------------------------------------------------------------------
    def latest(self) -> tuple[np.ndarray, np.ndarray]:
        """Latest poses ``(N, 3)`` of ``(x_m, y_m, yaw_rad)`` and their measurement times on the
        plant clock ``(N,)``, s (``-inf`` before the first pose)."""
        with self.lock:
            return self._state.copy(), self._stamp.copy()

    def status(self, now: float) -> tuple[np.ndarray, tuple[HealthReport, ...]]:
        """Per agent whether its estimate is trusted ``(N,)``, and the reports for the watchdog."""
        ok = np.ones(len(self.bodies), bool)
        reports: list[HealthReport] = []
        with self.lock:
            for i, h in enumerate(self.health):
                ok[i], found = h.status(now)
                reports.extend(found)
        return ok, tuple(reports)

    def stats(self) -> dict[str, dict[str, object]]:
        """Per body: payloads ``received`` (decoded poses), ``used``, ``invalid`` (untracked or
        below ``min_quality``), ``forwarded`` to the vehicle and ``dropped`` by kind (``version``,
        ``length``: payloads that were not poses). Plain data, for the flight's records."""
        with self.lock:
            return {
                h.body: {
                    "received": h.received,
                    "used": h.used,
                    "invalid": h.invalid,
                    "forwarded": self.forwarded[i],
                    "dropped": dict(sorted(h.dropped.items())),
                }
                for i, h in enumerate(self.health)
            }

    def keep_latency(self, on: bool = True) -> None:
        """Record every pose's transport latency in :attr:`latency_s` (for the benchmark)."""
        self._keep_latency = on

    # -- zenoh's thread -----------------------------------------------------------------------
    def _on_sample(self, i: int, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        rx = self.clock.now()
        rx_wall = self.wall()
        try:
            pose = decode(raw)
        except PayloadError as err:
            with self.lock:
                self.health[i].bad_payload(err.kind, str(err))
            return
        with self.lock:
            if not self.health[i].feed(pose, rx):
                return
            age = max(0.0, rx_wall - pose.t_s)
            if self._keep_latency:
                self.latency_s.append(rx_wall - pose.t_s)
            self._pose[i] = pose
            self._state[i] = (pose.position[0], pose.position[1], pose.yaw_rad)
            self._stamp[i] = stamp = rx - age
            forward = self._forward[i] if self.health[i].trusted else None
        if forward is not None:
            forward(pose, stamp)
            with self.lock:
                self.forwarded[i] += 1


def _extpose_sender(cf: object, integrity: EstimateIntegrity) -> Forward:
    """A :data:`Forward` that sends each pose to the Crazyflie ``cf`` as an external pose (CRTP
    localization port, generic channel, EXT_POSE), and tells its estimate's monitor, which
    then takes a jump of the estimate onto the pose for the estimator fusing it."""

    def send(pose: Pose, t_s: float) -> None:
        x, y, z = pose.position
        qx, qy, qz, qw = pose.quat
        cf.extpos.send_extpose(x, y, z, qx, qy, qz, qw)  # type: ignore[attr-defined]
        integrity.reference(t_s, x, y, z)

    return send
