"""The cflib links of a Crazyflie fleet, one per vehicle: connecting them all at once (and saying
which stalled where), the parameters, the estimator's settling, the telemetry log block and what
it carries, the link's health, and closing them quickly.

Example::

    fleet = Fleet(uris, names, mission.crazyflie, MonotonicClock())
    fleet.create()
    try:
        fleet.connect()                       # PlantError naming the URI on a failure
        pose, info = fleet.telemetry(fleet.links[0])
    finally:
        fleet.close()
"""

from __future__ import annotations

import collections
import math
import os
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cflib.crtp
import numpy as np
from cflib.crazyflie import Crazyflie
from cflib.crazyflie.log import LogConfig

from drivers.cf_timing import LogClock
from flightlab import dynamics
from flightlab.clock import Clock
from flightlab.errors import PlantError
from flightlab.mission import CrazyflieConfig

#: The estimate has settled when every position variance moved less than this (m^2) over the
#: last ESTIMATE_WINDOW samples (10 ms apart), within ``crazyflie.estimate_timeout_s``.
ESTIMATE_SPREAD = 1e-3
ESTIMATE_WINDOW = 10
#: Log variables of the telemetry block and the types they are fetched as.
LOG_VARIABLES = (
    ("stateEstimate.x", "float"),
    ("stateEstimate.y", "float"),
    ("stateEstimate.z", "float"),
    ("stateEstimate.yaw", "float"),
    ("pm.vbat", "float"),
    ("supervisor.info", "uint16_t"),
)


_drivers_ready = False
_drivers_lock = threading.Lock()


def init_drivers() -> None:
    """cflib's link drivers, once per process (``init_drivers`` appends on every call)."""
    global _drivers_ready
    with _drivers_lock:
        if not _drivers_ready:
            cflib.crtp.init_drivers()
            _drivers_ready = True


@dataclass
class Link:
    """One vehicle: its cflib object, the connection's progress and its latest telemetry.

    Telemetry fields are written by cflib's receive thread and read by the plant under ``lock``.
    """

    index: int
    name: str
    uri: str
    cf: Crazyflie | None = None
    established: threading.Event = field(default_factory=threading.Event)
    connected: threading.Event = field(default_factory=threading.Event)
    full: threading.Event = field(default_factory=threading.Event)
    failed: threading.Event = field(default_factory=threading.Event)
    fail_message: str = ""
    lost: bool = False
    lost_message: str = ""
    closing: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)
    # telemetry (plant clock for host times)
    samples: int = 0
    pose: tuple[float, float, float, float] = (math.nan, math.nan, math.nan, math.nan)
    vbat: float = math.nan
    info: int = 0
    rx_s: float = -math.inf
    stamp_s: float = -math.inf
    log_clock: LogClock = field(default_factory=LogClock)
    rx_times: collections.deque = field(default_factory=lambda: collections.deque(maxlen=512))
    #: Estimate samples ``(stamp_s, x, y, z, yaw_rad)`` not yet checked by the plant.
    estimates: collections.deque = field(default_factory=lambda: collections.deque(maxlen=1024))
    rtt_s: float = 0.0
    radio_quality: float = 1.0
    log_config: LogConfig | None = None

    def label(self) -> str:
        """The vehicle in messages: ``cf1 (radio://0/80/2M/E7E7E7E701)``."""
        return f"{self.name} ({self.uri})"


class Fleet:
    """The links to N vehicles (``uris`` and ``names`` in agent order), on the plant's clock.

    Telemetry fields of a :class:`Link` are written by cflib's receive thread and read under the
    link's ``lock`` (:meth:`telemetry`)."""

    def __init__(
        self, uris: Sequence[str], names: Sequence[str], config: CrazyflieConfig, clock: Clock
    ) -> None:
        self.cfg = config
        self.clock = clock
        self.links = [Link(i, names[i], uris[i]) for i in range(len(uris))]

    def now(self) -> float:
        """The plant clock, s."""
        return self.clock.now()

    def wait(self, done: Callable[[], bool], timeout_s: float, poll_s: float = 0.01) -> bool:
        """Poll ``done`` until true or the timeout; True if done (interruptible by Ctrl-C)."""
        deadline = self.now() + timeout_s
        while True:
            if done():
                return True
            if self.now() >= deadline:
                return False
            self.clock.sleep_until(min(self.now() + poll_s, deadline))

    def reachable(self) -> list[Link]:
        """Links that are up and recently heard from."""
        now = self.now()
        return [lk for lk in self.links if self.link_ok(lk, now)]

    def link_ok(self, link: Link, now: float) -> bool:
        """Up, and heard from within ``crazyflie.link_timeout_s``."""
        with link.lock:
            return not link.lost and now - link.rx_s <= self.cfg.link_timeout_s

    def telemetry(self, link: Link) -> tuple[tuple[float, float, float, float], int]:
        """The link's latest pose ``(x, y, z, yaw)`` and supervisor bitfield."""
        with link.lock:
            return link.pose, link.info

    def create(self) -> None:
        """cflib's drivers (once per process) and one ``Crazyflie`` per link, its callbacks set."""
        init_drivers()
        cache = os.path.expanduser(self.cfg.cache_dir) if self.cfg.cache_dir else None
        for link in self.links:
            cf = Crazyflie(rw_cache=cache)
            link.cf = cf
            cf.link_established.add_callback(lambda _uri, lk=link: lk.established.set())
            cf.connected.add_callback(lambda _uri, lk=link: lk.connected.set())
            cf.fully_connected.add_callback(lambda _uri, lk=link: lk.full.set())
            cf.connection_failed.add_callback(lambda _uri, msg, lk=link: self._on_failed(lk, msg))
            cf.connection_lost.add_callback(lambda _uri, msg, lk=link: self._on_lost(lk, msg))
            cf.disconnected.add_callback(lambda _uri, lk=link: self._on_lost(lk, "disconnected"))
            cf.link_statistics.latency_updated.add_callback(
                lambda ms, lk=link: setattr(lk, "rtt_s", float(ms) / 1000.0)
            )
            cf.link_statistics.link_quality_updated.add_callback(
                lambda q, lk=link: setattr(lk, "radio_quality", float(q) / 100.0)
            )

    def connect(self) -> None:
        """Open every link at once and wait for all (TOCs, parameter values); then set the
        parameters, wait for the estimators to settle and start the telemetry log block.
        Raises :class:`~flightlab.errors.PlantError` naming the URI and the stage it stalled in."""
        for link in self.links:
            link.cf.open_link(link.uri)  # asynchronous: the set-up runs in cflib's threads
        timeout = self.cfg.connect_timeout_s
        self.wait(lambda: all(lk.full.is_set() or lk.failed.is_set() for lk in self.links), timeout)
        problems = [self._connect_problem(lk, timeout) for lk in self.links]
        problems = [p for p in problems if p]
        if problems:
            raise PlantError("; ".join(problems))
        self._set_params()
        self._wait_for_estimators()
        self._start_telemetry()

    def _on_failed(self, link: Link, message: str) -> None:
        # cflib's message spans lines (a summary, maybe "Exception:...", a traceback): keep the
        # summary and the exception, on one line.
        lines = [ln.strip() for ln in str(message or "unknown").splitlines() if ln.strip()]
        keep = lines[:1] + [ln for ln in lines[1:2] if ln.startswith("Exception")]
        link.fail_message = " ".join(keep) or "unknown"
        link.failed.set()

    def _on_lost(self, link: Link, message: str) -> None:
        if link.closing:
            return
        with link.lock:
            link.lost = True
            first = str(message).strip().splitlines()
            link.lost_message = first[0] if first else "link lost"

    def _connect_problem(self, link: Link, timeout: float) -> str:
        if link.full.is_set() and not link.failed.is_set():
            return ""
        who = f"cannot connect to {link.label()}"
        if link.failed.is_set():
            msg = link.fail_message
            if "refused" in msg.lower():
                return (
                    f"{who}: nothing listens there (connection refused); check the URI and "
                    "that the vehicle (or 'flightlab vcf') runs"
                )
            return f"{who}: {msg}; check the URI, the radio dongle and that the vehicle is on"
        if not link.established.is_set():
            return (
                f"{who}: no reply within {timeout:g} s; the peer is silent: check the URI "
                "(channel, address), that the vehicle is on and in range"
            )
        if not link.connected.is_set():
            return (
                f"{who}: the link answered but the TOC download stalled for {timeout:g} s "
                "(a lost reply is never resent on udp://); retry, or raise "
                "crazyflie.connect_timeout_s"
            )
        return (
            f"{who}: parameter values did not all arrive within {timeout:g} s; retry, or raise "
            "crazyflie.connect_timeout_s"
        )

    def _set_params(self) -> None:
        wanted: list[tuple[str, float]] = [
            ("stabilizer.estimator", 2),
            ("kalman.resetEstimation", 1),
            ("kalman.resetEstimation", 0),
            *self.cfg.params,
        ]
        optional = {"stabilizer.estimator", "kalman.resetEstimation"}
        for name, value in wanted:
            pending: list[tuple[Link, threading.Event]] = []
            for link in self.links:
                cf = link.cf
                if cf.param.toc.get_element_by_complete_name(name) is None:
                    if name in optional:
                        continue
                    raise PlantError(
                        f"{link.label()} has no parameter {name}; check crazyflie.params "
                        "against the firmware's parameter list"
                    )
                done = threading.Event()
                group, pname = name.split(".")

                def cb(_name: str, _value: str, ev: threading.Event = done) -> None:
                    ev.set()

                cf.param.add_update_callback(group=group, name=pname, cb=cb)
                try:
                    cf.param.set_value(name, value)
                except AttributeError:
                    raise PlantError(
                        f"{link.label()}: parameter {name} is read-only; drop it from "
                        "crazyflie.params"
                    ) from None
                pending.append((link, done))
            for link, done in pending:
                if not self.wait(done.is_set, 2.0):
                    raise PlantError(
                        f"{link.label()} did not confirm parameter {name} = {value} within 2 s"
                    )

    def _wait_for_estimators(self) -> None:
        """After the estimator reset, wait until the position variances stop moving.

        As cflib's examples do: every ``kalman.varPX/Y/Z`` within ``ESTIMATE_SPREAD`` over the last
        ``ESTIMATE_WINDOW`` samples. Vehicles whose firmware does not log them are not waited for.
        """
        names = ("kalman.varPX", "kalman.varPY", "kalman.varPZ")
        links = [
            lk
            for lk in self.links
            if all(lk.cf.log.toc.get_element_by_complete_name(n) is not None for n in names)
        ]
        history: dict[int, collections.deque] = {
            lk.index: collections.deque(maxlen=ESTIMATE_WINDOW) for lk in links
        }
        configs = []
        for lk in links:
            conf = LogConfig(name="flightlab-estimate", period_in_ms=10)
            for n in names:
                conf.add_variable(n, "float")
            conf.data_received_cb.add_callback(
                lambda _ts, data, _conf, h=history[lk.index]: h.append([data[n] for n in names])
            )
            lk.cf.log.add_config(conf)
            conf.start()
            configs.append((lk, conf))

        def settled(lk: Link) -> bool:
            h = np.array(history[lk.index])
            return len(h) == ESTIMATE_WINDOW and bool(np.all(np.ptp(h, axis=0) < ESTIMATE_SPREAD))

        try:
            timeout = self.cfg.estimate_timeout_s
            if not self.wait(lambda: all(settled(lk) for lk in links), timeout):
                bad = [lk.label() for lk in links if not settled(lk)]
                raise PlantError(
                    f"the position estimate of {', '.join(bad)} did not settle within "
                    f"{timeout:g} s of the estimator reset; check the positioning "
                    "system (deck, base stations, motion capture) and that it stands still"
                )
        finally:
            for _lk, conf in configs:
                conf.delete()

    def _start_telemetry(self) -> None:
        period = self.cfg.log_period_ms
        for link in self.links:
            cf = link.cf
            for var, _ in LOG_VARIABLES:
                if cf.log.toc.get_element_by_complete_name(var) is None:
                    raise PlantError(
                        f"{link.label()} does not log {var}; update its firmware (flightlab "
                        "needs the supervisor port and supervisor.info, firmware 2025.02 or later)"
                    )
            conf = LogConfig(name="flightlab", period_in_ms=period)
            for var, fetch in LOG_VARIABLES:
                conf.add_variable(var, fetch)
            conf.data_received_cb.add_callback(
                lambda ts, data, _conf, lk=link: self._on_telemetry(lk, ts, data)
            )
            cf.log.add_config(conf)
            link.log_config = conf
            conf.start()
        ok = self.wait(lambda: all(lk.samples > 0 for lk in self.links), 2.0 + 0.01 * period)
        if not ok:
            silent = [lk.label() for lk in self.links if lk.samples == 0]
            raise PlantError(
                f"no telemetry from {', '.join(silent)} within 2 s of starting its log block"
            )

    def _on_telemetry(self, link: Link, timestamp_ms: int, data: dict) -> None:
        """A log packet (cflib's receive thread): pose, battery, supervisor, and the timing."""
        rx = self.now()
        with link.lock:
            stamp = link.log_clock.stamp(timestamp_ms, rx, link.rx_s, link.rtt_s)
            link.stamp_s = max(link.stamp_s, stamp)
            yaw = float(dynamics.wrap_angle(math.radians(data["stateEstimate.yaw"])))
            link.pose = (
                float(data["stateEstimate.x"]),
                float(data["stateEstimate.y"]),
                float(data["stateEstimate.z"]),
                yaw,
            )
            link.estimates.append((stamp, *link.pose))
            link.vbat = float(data["pm.vbat"])
            link.info = int(data["supervisor.info"])
            link.rx_s = rx
            link.rx_times.append(rx)
            link.samples += 1

    def close(self) -> None:
        """Close every link, in parallel (a few tenths of a second each)."""
        threads = []
        for lk in self.links:
            if lk.cf is None:
                continue
            lk.closing = True
            t = threading.Thread(target=close_link, args=(lk.cf,), name=f"cf-close-{lk.name}")
            t.daemon = True
            t.start()
            threads.append(t)
        for t in threads:
            t.join(timeout=3.0)


def close_link(cf: Crazyflie) -> None:
    """Close one link, quickly.

    cflib 0.1.34's ``close_link`` stops the link driver first and then waits up to 1 s for its
    packet thread, which wakes only when a packet arrives (or, after a link error, when its stop
    event is set); stopping that thread first, while the telemetry still flows, lets it end
    within one log period.
    """
    incoming = getattr(cf, "incoming", None)
    if incoming is not None and incoming.is_alive():
        incoming.stop()
        incoming.join(timeout=0.2)
    cf.close_link()
