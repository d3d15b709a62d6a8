"""The cflib links of a Crazyflie fleet, one per vehicle: connecting them all at once (and saying
which stalled where), what each vehicle's log offers, the parameters, the estimator's settling,
the telemetry log blocks and what they carry, the link's health, and closing them quickly.

What is read from a vehicle's log is decided from its log TOC (:func:`plan_log`): each of
:data:`SIGNALS` lists the variables that carry it, the first set the TOC has in full is used.

=============  ===================================================  ==============================
signal         variables (first choice, then the alternative)       without any of them
=============  ===================================================  ==============================
position       ``stateEstimate.x/y/z``; ``kalman.stateX/Y/Z``       refused at connect (required)
yaw            ``stateEstimate.yaw``; ``stabilizer.yaw``            refused at connect (required)
supervisor     ``supervisor.info``; the legacy ``sys.armed``,       refused at connect (required);
               ``sys.canfly``, ``sys.isFlying``, ``sys.isTumbled``  the legacy set: a warning (no
                                                                    lock bit)
battery        ``pm.vbat``                                          a warning: no battery checks
variances      ``kalman.varPX/varPY/varPZ``                         a warning: no estimate-settled
                                                                    check
motors         ``motor.m1..m4``                                     a warning: the motors' stop
                                                                    after landing is not confirmed
=============  ===================================================  ==============================

A refusal is a :class:`~flightlab.errors.PlantError` naming the vehicle and the variables; a
warning is a :class:`~flightlab.plant.Notice` (``log_missing``, ``log_fallback``) naming them and
what goes without them, passed to ``notify``.

Example::

    fleet = Fleet(uris, names, mission.crazyflie, MonotonicClock(), notify=print)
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

from drivers.cf_log import (
    MOTORS,
    SIGNALS,
    TELEMETRY,
    LogPlan,
    lacking,
    plan_log,
)
from drivers.cf_timing import LogClock
from flightlab import dynamics
from flightlab.clock import Clock
from flightlab.errors import PlantError
from flightlab.mission import CrazyflieConfig
from flightlab.plant import Notice

#: The estimate has settled when every position variance moved less than this (m^2) over the
#: last ESTIMATE_WINDOW samples (10 ms apart), within ``crazyflie.estimate_timeout_s``.
ESTIMATE_SPREAD = 1e-3
ESTIMATE_WINDOW = 10
#: Period of the motor log block (``motor.m1..m4``), ms: read only to confirm a stop.
MOTOR_LOG_PERIOD_MS = 100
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
    log_plan: LogPlan = field(default_factory=lambda: LogPlan({}))
    # the motor log (None: not logged); a motor counts as running above the firmware's idle thrust
    motors_on: bool | None = None
    motors_rx_s: float = -math.inf
    idle_thrust: float = 0.0

    def label(self) -> str:
        """The vehicle in messages: ``cf1 (radio://0/80/2M/E7E7E7E701)``."""
        return f"{self.name} ({self.uri})"


class Fleet:
    """The links to N vehicles (``uris`` and ``names`` in agent order), on the plant's clock.
    ``notify`` gets the warnings about what the vehicles' logs lack (:class:`Notice`).

    Telemetry fields of a :class:`Link` are written by cflib's receive thread and read under the
    link's ``lock`` (:meth:`telemetry`)."""

    def __init__(
        self,
        uris: Sequence[str],
        names: Sequence[str],
        config: CrazyflieConfig,
        clock: Clock,
        notify: Callable[[Notice], None] | None = None,
    ) -> None:
        self.cfg = config
        self.clock = clock
        self.notify = notify or (lambda _notice: None)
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
        """Open every link at once and wait for all (TOCs, parameter values); then check what
        each vehicle logs, set the parameters, wait for the estimators to settle and start the
        telemetry log blocks. Raises :class:`~flightlab.errors.PlantError` naming the URI and the
        stage it stalled in, or the log variables a vehicle lacks."""
        problems = [p for p in self.open_links().values() if p]
        if problems:
            raise PlantError("; ".join(problems))
        self._plan_logs()
        self._set_params()
        self._wait_for_estimators()
        self._start_telemetry()

    def open_links(self) -> dict[int, str]:
        """Open every link at once and wait until each finished cflib's set-up (TOCs,
        parameter values) or failed, up to ``crazyflie.connect_timeout_s``: per link index, ""
        or what went wrong and what to check."""
        for link in self.links:
            link.cf.open_link(link.uri)  # asynchronous: the set-up runs in cflib's threads
        timeout = self.cfg.connect_timeout_s
        self.wait(lambda: all(lk.full.is_set() or lk.failed.is_set() for lk in self.links), timeout)
        return {lk.index: self._connect_problem(lk, timeout) for lk in self.links}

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

    def _plan_logs(self) -> None:
        """Each vehicle's :class:`LogPlan` from its log TOC; a required signal it logs none of is a
        PlantError naming the variables, an optional one (or a fallback that sees less) a notice
        naming them and what goes without them (one per signal, naming every vehicle)."""
        logged = {
            lk.index: (lambda n, toc=lk.cf.log.toc: toc.get_element_by_complete_name(n) is not None)
            for lk in self.links
        }
        for lk in self.links:
            lk.log_plan = plan_log(logged[lk.index])
        refused = [
            f"{lk.label()} does not log {lacking(sig, logged[lk.index])}; flightlab needs it for "
            f"{sig.use}; check the vehicle's firmware build (cfclient's log TOC lists what it logs)"
            for sig in SIGNALS
            if sig.required
            for lk in self.links
            if sig.name not in lk.log_plan.used
        ]
        if refused:
            raise PlantError("; ".join(refused))
        for sig in SIGNALS:
            missing = [lk for lk in self.links if sig.name not in lk.log_plan.used]
            fallback = [
                lk
                for lk in self.links
                if sig.fallback and lk.log_plan.used.get(sig.name, sig.choices[0]) != sig.choices[0]
            ]
            if missing:
                what = lacking(sig, logged[missing[0].index])
                self._notify_about("log_missing", missing, f"not log {what}: {sig.use}")
            if fallback:
                used = ", ".join(n for n, _ in fallback[0].log_plan.used[sig.name])
                first = ", ".join(n for n, _ in sig.choices[0])
                self._notify_about(
                    "log_fallback", fallback, f"not log {first}, only {used}: {sig.fallback}"
                )

    def _notify_about(self, kind: str, links: Sequence[Link], what: str) -> None:
        """One notice about ``links``: ``cf1 (uri) does <what>``, ``cf1 (...), cf2 (...) do ...``."""
        who = ", ".join(lk.label() for lk in links)
        verb = "does" if len(links) == 1 else "do"
        agent = links[0].index if len(links) == 1 else None
        self.notify(Notice(kind, agent, f"{who} {verb} {what}"))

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
        """The telemetry block of every vehicle (what its :class:`LogPlan` has of
        :data:`TELEMETRY`) and, where it logs them, the motor block; waits for a first sample."""
        period = self.cfg.log_period_ms
        for link in self.links:
            cf = link.cf
            conf = LogConfig(name="flightlab", period_in_ms=period)
            for var, fetch in link.log_plan.variables(TELEMETRY):
                conf.add_variable(var, fetch)
            conf.data_received_cb.add_callback(
                lambda ts, data, _conf, lk=link: self._on_telemetry(lk, ts, data)
            )
            cf.log.add_config(conf)
            link.log_config = conf
            conf.start()
            if MOTORS.name in link.log_plan.used:
                # brushless motors idle above 0 while armed: "running" is above the idle thrust
                idle = cf.param.values.get("powerDist", {}).get("idleThrust")
                link.idle_thrust = float(idle) if idle is not None else 0.0
                motors = LogConfig(name="flightlab-motors", period_in_ms=MOTOR_LOG_PERIOD_MS)
                for var, fetch in link.log_plan.variables([MOTORS]):
                    motors.add_variable(var, fetch)
                motors.data_received_cb.add_callback(
                    lambda _ts, data, _conf, lk=link: self._on_motors(lk, data)
                )
                cf.log.add_config(motors)
                motors.start()
        ok = self.wait(lambda: all(lk.samples > 0 for lk in self.links), 2.0 + 0.01 * period)
        if not ok:
            silent = [lk.label() for lk in self.links if lk.samples == 0]
            raise PlantError(
                f"no telemetry from {', '.join(silent)} within 2 s of starting its log block"
            )

    def _on_telemetry(self, link: Link, timestamp_ms: int, data: dict) -> None:
        """A log packet (cflib's receive thread): pose, battery, supervisor, and the timing."""
        rx = self.now()
        plan = link.log_plan
        with link.lock:
            stamp = link.log_clock.stamp(timestamp_ms, rx, link.rx_s, link.rtt_s)
            link.stamp_s = max(link.stamp_s, stamp)
            x, y, z, yaw_deg = plan.pose(data)
            link.pose = (x, y, z, float(dynamics.wrap_angle(math.radians(yaw_deg))))
            link.estimates.append((stamp, *link.pose))
            link.vbat = plan.battery_v(data)
            link.info = plan.supervisor_info(data)
            link.rx_s = rx
            link.rx_times.append(rx)
            link.samples += 1

    def _on_motors(self, link: Link, data: dict) -> None:
        """A motor log packet (cflib's receive thread): whether any motor runs above idle."""
        rx = self.now()
        with link.lock:
            link.motors_on = any(float(v) > link.idle_thrust for v in data.values())
            link.motors_rx_s = rx

    def motors(self, link: Link) -> tuple[bool | None, float]:
        """Whether the link's motors run (None: not logged) and when that was heard, plant s."""
        with link.lock:
            return link.motors_on, link.motors_rx_s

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
