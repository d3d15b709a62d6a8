"""The ``Plant`` interface: the one seam between the control loop and any vehicle backend.

Lifecycle (enforced here, the same for every backend)::

    IDLE --connect()--> CONNECTED --arm()--> ARMED --takeoff()--> FLYING
    FLYING: begin_episode(), observe(), command() repeated
    FLYING --land()--> LANDED --disarm()--> CONNECTED --close()--> CLOSED
    any state --emergency_stop(reason)--> STOPPED --close()--> CLOSED

``observe()`` may be called from CONNECTED on (telemetry streams before flight, as in
ros2_control's inactive state); ``command()`` only while FLYING. Lifecycle calls block until done.

Use :func:`flight` to tie a flight to a scope: leaving the block lands, disarms and closes the
vehicles; an exception leaving it takes the emergency path first (land if the plant can, stop the
motors if landing fails)::

    with flight(plant):
        obs = plant.begin_episode(mission.starts)
        plant.command(np.zeros((plant.n_agents, 2)))

Timing: every ``Observation`` carries the plant's clock time ``t_s`` at which it was taken and,
per agent, the time ``stamp_s`` at which that agent's state was measured, so ``age_s`` is
first-class: a lockstep simulator has age 0 (or its configured latency); radio telemetry or
motion capture arriving asynchronously has real ages.
"""

from __future__ import annotations

import abc
import contextlib
import enum
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from flightlab.errors import LandingUnconfirmed, PlantError


class Phase(enum.Enum):
    """Where a plant is in its lifecycle."""

    IDLE = "idle"
    CONNECTED = "connected"
    ARMED = "armed"
    FLYING = "flying"
    LANDED = "landed"
    STOPPED = "stopped"
    CLOSED = "closed"


@dataclass(frozen=True)
class HealthReport:
    """Something a backend found wrong that the watchdog should act on (a state source's own
    checks, for example a motion-capture stream's rate): ``kind`` names it (the watchdog's trip
    kind), ``response`` is ``"warn"``, ``"hold"``, ``"land"`` or ``"stop"``, ``agent`` the agent
    (None: all) and ``message`` says what and by how much."""

    kind: str
    response: str
    agent: int | None
    message: str


@dataclass(frozen=True)
class Notice:
    """Something a backend found that the operator should know but the loop need not act on (a
    vehicle that does not log its battery, one that stays armed after landing): ``kind`` names it,
    ``agent`` the agent (None: several or all) and ``message`` says what and what it means. The
    loop records each as a ``warn`` event (:meth:`Plant.notices`)."""

    kind: str
    agent: int | None
    message: str


@dataclass(frozen=True)
class Health:
    """Health of every agent, arrays of shape ``(N,)``.

    ``link_ok``: the link to the vehicle is up. ``link_quality``: 0..1. ``battery_v``: battery
    voltage, V (NaN where unknown). ``estimate_ok``: the state estimate is trustworthy.
    ``locked``: the vehicle refuses to fly (crashed, emergency-stopped or locked by a watchdog).
    ``reports``: the backend's own findings for the watchdog (:class:`HealthReport`).
    """

    link_ok: np.ndarray
    link_quality: np.ndarray
    battery_v: np.ndarray
    estimate_ok: np.ndarray
    locked: np.ndarray
    reports: tuple[HealthReport, ...] = ()

    @staticmethod
    def nominal(n: int, battery_v: float = float("nan")) -> Health:
        """All links up, estimates good, nothing locked."""
        return Health(
            link_ok=np.ones(n, bool),
            link_quality=np.ones(n),
            battery_v=np.full(n, battery_v),
            estimate_ok=np.ones(n, bool),
            locked=np.zeros(n, bool),
        )


@dataclass(frozen=True)
class Observation:
    """State of all agents at one instant.

    ``t_s``: plant clock time when the observation was taken, s (monotonic).
    ``state``: ``(N, 3)`` array of ``(x_m, y_m, theta_rad)``.
    ``stamp_s``: ``(N,)`` plant clock time at which each agent's state was measured, s.
    """

    t_s: float
    state: np.ndarray
    stamp_s: np.ndarray
    health: Health

    @property
    def age_s(self) -> np.ndarray:
        """Per-agent age of the state, s."""
        return self.t_s - self.stamp_s


class Plant(abc.ABC):
    """A set of N vehicles flown together. Subclasses implement the ``_do_*`` hooks.

    The public methods check the lifecycle order and raise :class:`PlantError` when it is broken;
    a backend never needs to. Commands are ``(N, 2)`` arrays of ``(v_m_s, omega_rad_s)``; a
    backend clips them to its action bounds (``low``/``high``), never exceeds them.
    """

    def __init__(self, n_agents: int, low: np.ndarray, high: np.ndarray) -> None:
        self.n_agents = n_agents
        self.low = np.asarray(low, dtype=float)
        self.high = np.asarray(high, dtype=float)
        self._phase = Phase.IDLE
        self._notices: list[Notice] = []

    # -- lifecycle ---------------------------------------------------------------------------
    @property
    def phase(self) -> Phase:
        """Current lifecycle phase."""
        return self._phase

    def _require(self, op: str, *allowed: Phase) -> None:
        if self._phase not in allowed:
            want = " or ".join(p.value for p in allowed)
            raise PlantError(f"{op}() needs the plant {want}, but it is {self._phase.value}")

    def connect(self) -> None:
        """Open the links to every vehicle (blocks; backends bound it with a timeout)."""
        self._require("connect", Phase.IDLE)
        self._do_connect()
        self._phase = Phase.CONNECTED

    def arm(self) -> None:
        """Arm every vehicle (blocks)."""
        self._require("arm", Phase.CONNECTED)
        self._do_arm()
        self._phase = Phase.ARMED

    def takeoff(self) -> None:
        """Take off to flight height and hover (blocks until airborne)."""
        self._require("takeoff", Phase.ARMED)
        self._do_takeoff()
        self._phase = Phase.FLYING

    def begin_episode(self, starts: np.ndarray) -> Observation:
        """Bring every agent to its start pose ``(N, 3)`` (a sim resets; hardware flies there)."""
        self._require("begin_episode", Phase.FLYING)
        starts = np.asarray(starts, dtype=float)
        if starts.shape != (self.n_agents, 3):
            raise PlantError(f"begin_episode() needs starts of shape ({self.n_agents}, 3)")
        return self._do_begin_episode(starts)

    def observe(self) -> Observation:
        """The latest state of every agent (does not block on new data)."""
        self._require("observe", Phase.CONNECTED, Phase.ARMED, Phase.FLYING, Phase.LANDED)
        return self._do_observe()

    def command(self, action: np.ndarray) -> None:
        """Send one ``(v_m_s, omega_rad_s)`` command per agent, clipped to the bounds."""
        self._require("command", Phase.FLYING)
        action = np.asarray(action, dtype=float)
        if action.shape != (self.n_agents, 2) or not np.all(np.isfinite(action)):
            raise PlantError(f"command() needs a finite array of shape ({self.n_agents}, 2)")
        self._do_command(np.clip(action, self.low, self.high))

    def land(self) -> None:
        """Land every vehicle (blocks until down). A :class:`LandingUnconfirmed` leaves the plant
        landed (the motors are idle) and says which vehicle it could not confirm."""
        self._require("land", Phase.FLYING, Phase.ARMED)
        try:
            self._do_land()
        except LandingUnconfirmed:
            self._phase = Phase.LANDED
            raise
        self._phase = Phase.LANDED

    def disarm(self) -> None:
        """Disarm every vehicle."""
        self._require("disarm", Phase.LANDED, Phase.ARMED)
        self._do_disarm()
        self._phase = Phase.CONNECTED

    def emergency_stop(self, reason: str) -> None:
        """Stop every motor now, from any phase (idempotent). The vehicles may fall."""
        if self._phase in (Phase.IDLE, Phase.CLOSED, Phase.STOPPED):
            return
        try:
            self._do_emergency_stop(reason)
        finally:
            self._phase = Phase.STOPPED

    def close(self) -> None:
        """Close every link (idempotent). Flying vehicles are stopped first."""
        if self._phase is Phase.CLOSED:
            return
        if self._phase in (Phase.FLYING, Phase.ARMED):
            self.emergency_stop("closed while flying")
        try:
            if self._phase is not Phase.IDLE:
                self._do_close()
        finally:
            self._phase = Phase.CLOSED

    def notices(self) -> list[Notice]:
        """The backend's notices (:class:`Notice`) since the last call, oldest first; each is
        returned once. Does not block; valid in every phase, after :meth:`close` too."""
        out, self._notices = self._notices, []
        return out

    def _notice(self, kind: str, agent: int | None, message: str) -> None:
        """Tell the operator something (a backend's hook; see :class:`Notice`)."""
        self._notices.append(Notice(kind, agent, message))

    def stats(self) -> dict[str, Any]:
        """Plain-data counts the backend kept over the flight, by topic (for example ``mocap``:
        poses received, used and dropped per body), for the records and ``summary.json``; empty
        by default. Does not block; valid after :meth:`close` too."""
        return {}

    # -- backend hooks -----------------------------------------------------------------------
    @abc.abstractmethod
    def _do_connect(self) -> None: ...

    @abc.abstractmethod
    def _do_arm(self) -> None: ...

    @abc.abstractmethod
    def _do_takeoff(self) -> None: ...

    @abc.abstractmethod
    def _do_begin_episode(self, starts: np.ndarray) -> Observation: ...

    @abc.abstractmethod
    def _do_observe(self) -> Observation: ...

    @abc.abstractmethod
    def _do_command(self, action: np.ndarray) -> None: ...

    @abc.abstractmethod
    def _do_land(self) -> None: ...

    @abc.abstractmethod
    def _do_disarm(self) -> None: ...

    @abc.abstractmethod
    def _do_emergency_stop(self, reason: str) -> None: ...

    @abc.abstractmethod
    def _do_close(self) -> None: ...


@contextlib.contextmanager
def flight(plant: Plant) -> Iterator[Plant]:
    """Connect, arm and take off; on leaving, land, disarm and close, whatever happened.

    If an exception leaves the block, the plant tries a graceful landing first and, if that fails
    too, stops the motors; the exception then propagates. A landing that could not be confirmed
    (:class:`LandingUnconfirmed`) still disarms, and its error propagates (after an exception, the
    exception does).
    """
    try:
        plant.connect()
        plant.arm()
        plant.takeoff()
        yield plant
    except BaseException:
        _emergency_exit(plant)
        raise
    else:
        try:
            if plant.phase in (Phase.FLYING, Phase.ARMED):
                plant.land()
        finally:
            if plant.phase is Phase.LANDED:
                plant.disarm()
    finally:
        plant.close()


def _emergency_exit(plant: Plant) -> None:
    """Bring the vehicles to a safe state after a failure: land if possible, else stop."""
    try:
        if plant.phase in (Phase.FLYING, Phase.ARMED):
            try:
                plant.land()
            except LandingUnconfirmed:
                pass  # down, motors idle; the exception that brought us here is the one to tell
            plant.disarm()
            return
    except Exception:  # noqa: BLE001 - the landing failed; stopping the motors is all that is left
        pass
    plant.emergency_stop("exception during flight")
