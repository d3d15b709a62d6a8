"""Where the Crazyflie plant's poses come from: the :class:`StateSource` interface, and its default,
each vehicle's own estimate (:class:`OnboardEstimate`); motion capture is
:class:`drivers.mocap.MocapSource`.

Example::

    source = OnboardEstimate()
    source.start(plant)             # the plant's links are connected and streaming
    poses, stamps = source.latest()
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from flightlab.plant import HealthReport

if TYPE_CHECKING:
    from drivers.cf_integrity import EstimateIntegrity
    from drivers.cf_link import Fleet, Link


class LinkedPlant(Protocol):
    """What a :class:`StateSource` reads of the Crazyflie plant: its connected links, in agent
    order, the fleet that holds their telemetry, and the monitors of their own estimates (told
    of every external pose a source sends, :meth:`EstimateIntegrity.reference`)."""

    links: list[Link]
    fleet: Fleet
    integrity: list[EstimateIntegrity]


class StateSource(Protocol):
    """Where the agents' poses come from: the on-board estimate (:class:`OnboardEstimate`) or
    motion capture (:class:`drivers.mocap.MocapSource`).

    ``start`` runs once the links are connected (before arming) and may refuse the flight with a
    :class:`PlantError`. ``latest()`` returns poses ``(N, 3)`` of ``(x_m, y_m, theta_rad)`` and,
    per agent, the plant clock time at which each was measured, s (``-inf`` before the first
    measurement). ``status(now)`` says per agent whether the estimate is trusted ``(N,)`` and
    what the watchdog should hear (:class:`~flightlab.plant.HealthReport`). ``stats()`` gives
    plain-data counts for the flight's records (empty where there are none).
    """

    def start(self, plant: LinkedPlant) -> None: ...

    def latest(self) -> tuple[np.ndarray, np.ndarray]: ...

    def status(self, now: float) -> tuple[np.ndarray, tuple[HealthReport, ...]]: ...

    def stats(self) -> dict[str, Any]: ...

    def stop(self) -> None: ...


class OnboardEstimate:
    """Poses from each vehicle's own state estimate (``stateEstimate.*`` in the telemetry block)."""

    def __init__(self) -> None:
        self._links: list[Link] = []

    def start(self, plant: LinkedPlant) -> None:
        """Read from ``plant``'s links (their telemetry is already streaming)."""
        self._links = plant.links

    def latest(self) -> tuple[np.ndarray, np.ndarray]:
        """Latest poses ``(N, 3)`` and their measurement times ``(N,)`` on the plant clock, s."""
        n = len(self._links)
        state = np.full((n, 3), np.nan)
        stamp = np.full(n, -np.inf)
        for i, link in enumerate(self._links):
            with link.lock:
                x, y, _, yaw = link.pose
                state[i] = (x, y, yaw)
                stamp[i] = link.stamp_s
        return state, stamp

    def status(self, now: float) -> tuple[np.ndarray, tuple[HealthReport, ...]]:
        """Every estimate trusted (the firmware's own checks show as its supervisor state)."""
        return np.ones(len(self._links), bool), ()

    def stats(self) -> dict[str, Any]:
        """Nothing to count beyond the plant's own telemetry."""
        return {}

    def stop(self) -> None:
        """Nothing to release: the telemetry belongs to the plant."""
