"""The Crazyflie plant: N real (or virtual) Crazyflies through cflib, one URI per agent.

The lifecycle of :class:`~flightlab.plant.Plant` maps onto the vehicles like this:

============  ===================================================================================
phase step    what the vehicles are told (every step confirmed from telemetry, with a deadline)
============  ===================================================================================
connect       open every link at once with cflib's asynchronous ``Crazyflie.open_link`` and wait
              for all of them (link, log and param TOCs through the TOC cache, parameter values)
              up to ``crazyflie.connect_timeout_s``; a failure closes every link and names the URI,
              the stage it stalled in and what to check. Then set the parameters (Kalman estimator,
              an estimator reset, the mission's ``crazyflie.params``) and start one log block per
              vehicle at ``crazyflie.log_period_ms``.
arm           the supervisor's arming request (cflib falls back to the legacy platform request on
              protocol versions below 12), until the supervisor reports armed
takeoff       high-level commander take-off to ``flight_height_m`` over ``takeoff_duration_s``
begin_episode notify-setpoint-stop, then a high-level go-to to each agent's start pose (skipped
              when every agent is already there)
command       one streamed setpoint per agent per tick (the loop's rate), see below
land          notify-setpoint-stop, then a high-level land over ``land_duration_s``; a second
              Ctrl-C while landing stops the motors at once
disarm        after the supervisor stops counting the vehicle as flying (the firmware's 2 s
              hysteresis: disarming earlier locks it), a disarm request
emergency     the supervisor's emergency stop (locks the vehicle until it is rebooted)
close         every link closed (after a zero setpoint cflib sends itself)
============  ===================================================================================

**The unicycle command.** ``(v_m_s, omega_rad_s)`` becomes, with ``setpoint_mode: hover``, a hover
setpoint: body-frame forward speed ``vx = v`` m/s, ``vy = 0``, yaw rate ``degrees(omega)`` deg/s
(counter-clockwise positive, as ``stateEstimate.yaw``) and the absolute height
``flight_height_m``; heading is the vehicle's yaw. With ``setpoint_mode: velocity_world``, a
world-frame velocity whose direction is the mid-step heading ``theta + omega dt / 2`` and whose
length is ``v sinc(omega dt / 2)`` (``dt`` the control period), so that holding it for one period
ends where the exact unicycle arc ends; ``vz`` steers the height back to ``flight_height_m``.

**State and health.** One log block per vehicle carries ``stateEstimate.x/y/z/yaw``, ``pm.vbat``
and ``supervisor.info``. The pose comes from a :class:`StateSource`: :class:`OnboardEstimate` (the
vehicle's own estimate from that block) is the default; a motion-capture source can replace it.
Log timestamps (the vehicle's ms clock) are mapped onto the plant clock with the lowest observed
transport delay, less half the link's round-trip time (cflib's pings), so ``age_s`` includes the
latency, conservatively. ``link_ok`` is false once cflib reports the link lost or no telemetry came
for ``link_timeout_s``; ``link_quality`` is the share of the expected log packets received in the
last second; ``locked`` is the supervisor's locked, crashed or tumbled bit.

Example::

    plant = CrazyfliePlant.from_mission(mission, uris=["radio://0/80/2M/E7E7E7E701"])
    with flight(plant):
        obs = plant.begin_episode(mission.starts)
        plant.command(np.zeros((mission.n_agents, 2)))
"""

from __future__ import annotations

import collections
import logging
import math
import os
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import cflib.crtp
import numpy as np
from cflib.crazyflie import Crazyflie
from cflib.crazyflie.log import LogConfig

from flightlab import dynamics
from flightlab.clock import Clock, MonotonicClock
from flightlab.errors import ConfigError, PlantError
from flightlab.mission import Mission
from flightlab.plant import Health, Observation, Plant
from flightlab.settings.plant import CrazyflieConfig

# cflib reports link errors through logging; the plant turns them into health and errors, so keep
# them off stderr unless the application configures logging itself.
logging.getLogger("cflib").addHandler(logging.NullHandler())

#: Supervisor bitfield bits (``supervisor.info``).
BIT_ARMED = 1 << 1
BIT_FLYING = 1 << 4
BIT_TUMBLED = 1 << 5
BIT_LOCKED = 1 << 6
BIT_CRASHED = 1 << 7
BIT_HL_FINISHED = 1 << 9
BIT_NAMES = (
    "can be armed",
    "armed",
    "auto-armed",
    "can fly",
    "flying",
    "tumbled",
    "locked",
    "crashed",
    "high-level commander active",
    "trajectory finished",
    "high-level commander disabled",
)
#: How long the last streamed setpoint stays valid after notify-setpoint-stop, ms.
NOTIFY_STOP_VALID_MS = 500
#: The estimate has settled when every position variance moved less than this (m^2) over the
#: last ESTIMATE_WINDOW samples (10 ms apart), within ``crazyflie.estimate_timeout_s``.
ESTIMATE_SPREAD = 1e-3
ESTIMATE_WINDOW = 10
#: A landed vehicle is below this height, m.
LANDED_Z_M = 0.05
#: Log variables of the telemetry block and the types they are fetched as.
LOG_VARIABLES = (
    ("stateEstimate.x", "float"),
    ("stateEstimate.y", "float"),
    ("stateEstimate.z", "float"),
    ("stateEstimate.yaw", "float"),
    ("pm.vbat", "float"),
    ("supervisor.info", "uint16_t"),
)


def velocity_world_setpoint(
    v_m_s: float, omega_rad_s: float, theta_rad: float, dt_s: float
) -> tuple[float, float]:
    """World-frame velocity ``(vx, vy)`` m/s that, held for ``dt_s`` while the yaw turns at
    ``omega_rad_s``, ends where the unicycle's exact arc from heading ``theta_rad`` ends.

    The arc's chord points along the mid-step heading ``theta + omega dt / 2`` and is
    ``v dt sinc(omega dt / 2)`` long (``sinc(a) = sin(a) / a``).
    """
    half = 0.5 * omega_rad_s * dt_s
    sinc = 1.0 - half * half / 6.0 if abs(half) < 1e-4 else math.sin(half) / half
    speed = v_m_s * sinc
    return speed * math.cos(theta_rad + half), speed * math.sin(theta_rad + half)


def describe_supervisor(info: int) -> str:
    """The supervisor bitfield in words, for messages: ``0x001a (armed, can fly, flying)``."""
    words = [name for bit, name in enumerate(BIT_NAMES) if info >> bit & 1]
    return f"0x{info:04x} ({', '.join(words) or 'nothing set'})"


_drivers_ready = False
_drivers_lock = threading.Lock()


def _init_drivers() -> None:
    """cflib's link drivers, once per process (``init_drivers`` appends on every call)."""
    global _drivers_ready
    with _drivers_lock:
        if not _drivers_ready:
            cflib.crtp.init_drivers()
            _drivers_ready = True


@dataclass
class _Link:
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
    vehicle_s: float = 0.0
    offset_s: float | None = None
    raw_ms: int | None = None
    wraps_ms: int = 0
    rx_times: collections.deque = field(default_factory=lambda: collections.deque(maxlen=512))
    rtt_s: float = 0.0
    radio_quality: float = 1.0
    log_config: LogConfig | None = None

    def label(self) -> str:
        return f"{self.name} ({self.uri})"


class StateSource(Protocol):
    """Where the agents' poses come from: the on-board estimate here, motion capture later.

    ``latest()`` returns poses ``(N, 3)`` of ``(x_m, y_m, theta_rad)`` and, per agent, the plant
    clock time at which each was measured, s (``-inf`` before the first measurement).
    """

    def start(self, plant: CrazyfliePlant) -> None: ...

    def latest(self) -> tuple[np.ndarray, np.ndarray]: ...

    def stop(self) -> None: ...


class OnboardEstimate:
    """Poses from each vehicle's own state estimate (``stateEstimate.*`` in the telemetry block)."""

    def __init__(self) -> None:
        self._links: list[_Link] = []

    def start(self, plant: CrazyfliePlant) -> None:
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

    def stop(self) -> None:
        """Nothing to release: the telemetry belongs to the plant."""


class CrazyfliePlant(Plant):
    """Crazyflies behind the :class:`Plant` interface (see the module docstring)."""

    def __init__(
        self,
        n_agents: int,
        low: np.ndarray,
        high: np.ndarray,
        uris: Sequence[str],
        names: Sequence[str],
        config: CrazyflieConfig,
        dt_s: float,
        clock: Clock | None = None,
        state_source: StateSource | None = None,
        battery_min_v: float = 0.0,
    ) -> None:
        super().__init__(n_agents, low, high)
        self.battery_min_v = float(battery_min_v)
        if len(uris) != n_agents or len(names) != n_agents:
            raise ConfigError("--uri", f"{len(uris)} URI(s) for {n_agents} agent(s)")
        self.cfg = config
        self.dt_s = float(dt_s)
        self._clock = clock or MonotonicClock()
        self.links = [_Link(i, names[i], uris[i]) for i in range(n_agents)]
        self.source: StateSource = state_source or OnboardEstimate()
        self._airborne = False
        self._may_spin = False  # armed (or arming): an emergency stop has something to stop
        self._streaming = False
        self._keepalive_stop = threading.Event()
        self._keepalive: threading.Thread | None = None

    @classmethod
    def from_mission(
        cls,
        mission: Mission,
        clock: Clock | None = None,
        uris: Sequence[str] | None = None,
        state_source: StateSource | None = None,
    ) -> CrazyfliePlant:
        """A plant for ``mission``: URIs from ``uris`` (in agent order) or ``agents[i].uri``."""
        if uris is None:
            missing = [a.name for a in mission.agents if not a.uri]
            if missing:
                raise ConfigError(
                    "agents",
                    f"agent(s) {', '.join(missing)} have no uri; add one per agent to the "
                    "mission or pass --uri URI1,URI2,... (one per agent, in order)",
                )
            uris = [a.uri for a in mission.agents]  # type: ignore[misc]
        uris = [u.strip() for u in uris]
        if len(uris) != mission.n_agents:
            raise ConfigError(
                "--uri",
                f"{len(uris)} URI(s) for {mission.n_agents} agent(s); give one per agent, in "
                "the mission's agent order",
            )
        for u in uris:
            if "://" not in u:
                raise ConfigError(
                    "--uri",
                    f"{u!r} is not a URI; use radio://0/80/2M/E7E7E7E7E7 or udp://HOST:PORT",
                )
        if len(set(uris)) != len(uris):
            raise ConfigError("--uri", "two agents share a URI; every vehicle needs its own")
        return cls(
            mission.n_agents,
            mission.actions.low,
            mission.actions.high,
            uris,
            [a.name for a in mission.agents],
            mission.crazyflie,
            mission.dt_s,
            clock,
            state_source,
            battery_min_v=mission.watchdog.battery_warn_v,
        )

    # -- small helpers ------------------------------------------------------------------------
    def _now(self) -> float:
        return self._clock.now()

    def _wait(self, done: Callable[[], bool], timeout_s: float, poll_s: float = 0.01) -> bool:
        """Poll ``done`` until true or the timeout; True if done (interruptible by Ctrl-C)."""
        deadline = self._now() + timeout_s
        while True:
            if done():
                return True
            if self._now() >= deadline:
                return False
            self._clock.sleep_until(min(self._now() + poll_s, deadline))

    def _reachable(self) -> list[_Link]:
        """Links that are up and recently heard from."""
        now = self._now()
        return [lk for lk in self.links if self._link_ok(lk, now)]

    def _link_ok(self, link: _Link, now: float) -> bool:
        with link.lock:
            return not link.lost and now - link.rx_s <= self.cfg.link_timeout_s

    def _telemetry(self, link: _Link) -> tuple[tuple[float, float, float, float], int]:
        with link.lock:
            return link.pose, link.info

    # -- connect ------------------------------------------------------------------------------
    def _do_connect(self) -> None:
        _init_drivers()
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
        try:
            for link in self.links:
                link.cf.open_link(link.uri)  # asynchronous: the set-up runs in cflib's threads
            timeout = self.cfg.connect_timeout_s
            self._wait(
                lambda: all(lk.full.is_set() or lk.failed.is_set() for lk in self.links), timeout
            )
            problems = [self._connect_problem(lk, timeout) for lk in self.links]
            problems = [p for p in problems if p]
            if problems:
                raise PlantError("; ".join(problems))
            self._set_params()
            self._wait_for_estimators()
            self._start_telemetry()
            self.source.start(self)
        except BaseException:
            self._close_links()
            raise

    def _on_failed(self, link: _Link, message: str) -> None:
        # cflib's message spans lines (a summary, maybe "Exception:...", a traceback): keep the
        # summary and the exception, on one line.
        lines = [ln.strip() for ln in str(message or "unknown").splitlines() if ln.strip()]
        keep = lines[:1] + [ln for ln in lines[1:2] if ln.startswith("Exception")]
        link.fail_message = " ".join(keep) or "unknown"
        link.failed.set()

    def _on_lost(self, link: _Link, message: str) -> None:
        if link.closing:
            return
        with link.lock:
            link.lost = True
            first = str(message).strip().splitlines()
            link.lost_message = first[0] if first else "link lost"

    def _connect_problem(self, link: _Link, timeout: float) -> str:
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
            pending: list[tuple[_Link, threading.Event]] = []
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
                if not self._wait(done.is_set, 2.0):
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

        def settled(lk: _Link) -> bool:
            h = np.array(history[lk.index])
            return len(h) == ESTIMATE_WINDOW and bool(np.all(np.ptp(h, axis=0) < ESTIMATE_SPREAD))

        try:
            timeout = self.cfg.estimate_timeout_s
            if not self._wait(lambda: all(settled(lk) for lk in links), timeout):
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
        ok = self._wait(lambda: all(lk.samples > 0 for lk in self.links), 2.0 + 0.01 * period)
        if not ok:
            silent = [lk.label() for lk in self.links if lk.samples == 0]
            raise PlantError(
                f"no telemetry from {', '.join(silent)} within 2 s of starting its log block"
            )

    def _on_telemetry(self, link: _Link, timestamp_ms: int, data: dict) -> None:
        """A log packet (cflib's receive thread): pose, battery, supervisor, and the timing."""
        rx = self._now()
        with link.lock:
            if link.raw_ms is not None and timestamp_ms < link.raw_ms - (1 << 23):
                link.wraps_ms += 1 << 24  # the 24-bit ms counter wrapped (every 4.7 h)
            link.raw_ms = timestamp_ms
            t_vehicle = (timestamp_ms + link.wraps_ms) / 1000.0
            sample = rx - t_vehicle
            if link.offset_s is None:
                link.offset_s = sample
            else:
                # the lowest delay seen, allowed to drift by 100 ppm between the two clocks
                link.offset_s = min(link.offset_s + 1e-4 * (rx - link.rx_s), sample)
            stamp = min(t_vehicle + link.offset_s - 0.5 * link.rtt_s, rx)
            link.stamp_s = max(link.stamp_s, stamp)
            yaw = float(dynamics.wrap_angle(math.radians(data["stateEstimate.yaw"])))
            link.pose = (
                float(data["stateEstimate.x"]),
                float(data["stateEstimate.y"]),
                float(data["stateEstimate.z"]),
                yaw,
            )
            link.vbat = float(data["pm.vbat"])
            link.info = int(data["supervisor.info"])
            link.rx_s = rx
            link.rx_times.append(rx)
            link.samples += 1

    # -- arm, take off, fly, land -------------------------------------------------------------
    def _do_arm(self) -> None:
        for link in self.links:
            _, info = self._telemetry(link)
            if info & (BIT_LOCKED | BIT_CRASHED | BIT_TUMBLED):
                raise PlantError(
                    f"{link.label()} is locked or crashed (supervisor {describe_supervisor(info)}); "
                    "reboot it and check it stands level"
                )
            with link.lock:
                vbat = link.vbat
            if vbat < self.battery_min_v:
                raise PlantError(
                    f"{link.label()} battery {vbat:.2f} V is below {self.battery_min_v:.2f} V "
                    "(watchdog.battery_warn_v) before take-off; charge or swap it"
                )
        self._may_spin = True
        if not self.cfg.arm:
            return
        self._until(
            "arm",
            self.links,
            lambda lk: lk.cf.supervisor.send_arming_request(True),
            lambda lk: bool(self._telemetry(lk)[1] & BIT_ARMED),
            0.3,
            2.0,
            "refused to arm (supervisor {state}); check it stands level and is not locked",
        )
        if self.cfg.estop_watchdog:
            self._keepalive_stop.clear()
            self._keepalive = threading.Thread(
                target=self._keepalive_loop, name="cf-estop-keepalive", daemon=True
            )
            self._keepalive.start()

    def _keepalive_loop(self) -> None:
        while not self._keepalive_stop.wait(0.2):
            for link in self.links:
                if link.cf is not None:
                    link.cf.supervisor.send_emergency_stop_watchdog()

    def _until(
        self,
        what: str,
        links: Sequence[_Link],
        send: Callable[[_Link], None],
        done: Callable[[_Link], bool],
        resend_s: float,
        timeout_s: float,
        failure: str,
        tries: int = 3,
    ) -> None:
        """Send to every link, wait until ``done`` for all, resend to laggards every ``resend_s``."""
        for lk in links:
            send(lk)
        start = self._now()
        sent = dict.fromkeys((lk.index for lk in links), start)
        count = dict.fromkeys((lk.index for lk in links), 1)
        while True:
            waiting = [lk for lk in links if not done(lk)]
            if not waiting:
                return
            now = self._now()
            lost = [lk for lk in waiting if not self._link_ok(lk, now)]
            if lost:
                raise PlantError(
                    f"link to {lost[0].label()} lost during {what} ({lost[0].lost_message or 'no telemetry'})"
                )
            locked = [lk for lk in waiting if self._telemetry(lk)[1] & (BIT_LOCKED | BIT_CRASHED)]
            if locked and what != "landing":  # a locked vehicle is down: landing is done
                info = self._telemetry(locked[0])[1]
                raise PlantError(
                    f"{locked[0].label()} locked during {what} (supervisor "
                    f"{describe_supervisor(info)}); reboot it"
                )
            if now - start >= timeout_s:
                lk = waiting[0]
                pose, info = self._telemetry(lk)
                state = describe_supervisor(info)
                raise PlantError(
                    f"{lk.label()} " + failure.format(state=state, z=pose[2], x=pose[0], y=pose[1])
                )
            for lk in waiting:
                if now - sent[lk.index] >= resend_s and count[lk.index] < tries:
                    send(lk)
                    sent[lk.index] = now
                    count[lk.index] += 1
            self._clock.sleep_until(now + 0.01)

    def _do_takeoff(self) -> None:
        h = self.cfg.flight_height_m
        duration = self.cfg.takeoff_duration_s
        self._airborne = True  # from the first command on, landing is the way down
        self._until(
            "take-off",
            self.links,
            lambda lk: lk.cf.high_level_commander.takeoff(h, duration, yaw=None),
            lambda lk: self._telemetry(lk)[0][2] >= 0.9 * h,
            duration + 0.5,
            2.0 * duration + 2.0,
            "did not reach the flight height (z {z:.2f} m, supervisor {state})",
        )
        self._clock.sleep_until(self._now() + 0.1 * duration)  # the last tenth of the climb

    def _notify_stop(self) -> None:
        if self._streaming:
            for link in self.links:
                link.cf.commander.send_notify_setpoint_stop(NOTIFY_STOP_VALID_MS)
            self._streaming = False

    def _at(self, link: _Link, target: np.ndarray) -> bool:
        (x, y, _z, yaw), _ = self._telemetry(link)
        dist = math.hypot(x - target[0], y - target[1])
        dyaw = abs(float(dynamics.wrap_angle(yaw - target[2])))
        return dist <= self.cfg.start_tolerance_m and dyaw <= self.cfg.start_tolerance_rad

    def _do_begin_episode(self, starts: np.ndarray) -> Observation:
        cfg = self.cfg
        if not all(self._at(lk, starts[lk.index]) for lk in self.links):
            self._notify_stop()
            duration = 1.0
            for lk in self.links:
                (x, y, _z, yaw), _ = self._telemetry(lk)
                t = starts[lk.index]
                dist = math.hypot(x - t[0], y - t[1])
                dyaw = abs(float(dynamics.wrap_angle(yaw - t[2])))
                duration = max(
                    duration, dist / cfg.transit_speed_m_s, dyaw / cfg.transit_yaw_rate_rad_s
                )
            h = cfg.flight_height_m

            def go(lk: _Link) -> None:
                x, y, th = (float(v) for v in starts[lk.index])
                lk.cf.high_level_commander.go_to(x, y, h, th, duration)

            self._until(
                "the flight to the start",
                self.links,
                go,
                lambda lk: self._at(lk, starts[lk.index]),
                duration + 1.0,
                2.0 * duration + 3.0,
                "did not reach its start (at x {x:.2f}, y {y:.2f} m; supervisor {state})",
            )
        return self._do_observe()

    def _do_observe(self) -> Observation:
        state, stamp = self.source.latest()
        now = self._now()
        n = self.n_agents
        link_ok = np.zeros(n, bool)
        quality = np.zeros(n)
        battery = np.full(n, np.nan)
        locked = np.zeros(n, bool)
        expected = 1000.0 / self.cfg.log_period_ms  # packets in the last second
        for lk in self.links:
            i = lk.index
            with lk.lock:
                link_ok[i] = not lk.lost and now - lk.rx_s <= self.cfg.link_timeout_s
                recent = sum(1 for t in lk.rx_times if now - t <= 1.0)
                quality[i] = min(1.0, recent / expected, lk.radio_quality) if link_ok[i] else 0.0
                battery[i] = lk.vbat
                locked[i] = bool(lk.info & (BIT_LOCKED | BIT_CRASHED | BIT_TUMBLED))
        estimate_ok = np.all(np.isfinite(state), axis=1)
        stamp = np.minimum(stamp, now)
        health = Health(link_ok, quality, battery, estimate_ok, locked)
        return Observation(now, state, stamp, health)

    def _do_command(self, action: np.ndarray) -> None:
        h = self.cfg.flight_height_m
        world = self.cfg.setpoint_mode == "velocity_world"
        if world:
            state, _ = self.source.latest()
        for lk in self.links:
            v, w = (float(a) for a in action[lk.index])
            yawrate_deg_s = math.degrees(w)
            if world:
                vx, vy = velocity_world_setpoint(v, w, float(state[lk.index, 2]), self.dt_s)
                z = self._telemetry(lk)[0][2]
                vz = max(-0.2, min(0.2, h - z)) if math.isfinite(z) else 0.0  # back to height
                lk.cf.commander.send_velocity_world_setpoint(vx, vy, vz, yawrate_deg_s)
            else:
                lk.cf.commander.send_hover_setpoint(v, 0.0, yawrate_deg_s, h)
        self._streaming = True

    def _do_land(self) -> None:
        if not self._airborne:
            return
        try:
            self._notify_stop()
            duration = self.cfg.land_duration_s
            reachable = self._reachable()
            for lk in self.links:
                if lk not in reachable:  # may still hear us: tell it too, but do not wait for it
                    lk.cf.high_level_commander.land(0.0, duration, yaw=None)
            self._until(
                "landing",
                reachable,
                lambda lk: lk.cf.high_level_commander.land(0.0, duration, yaw=None),
                lambda lk: self._landed(lk),
                duration + 1.0,
                2.0 * duration + 3.0,
                "did not land (z {z:.2f} m, supervisor {state})",
            )
            self._airborne = False
        except KeyboardInterrupt:
            self._stop_motors()  # a second Ctrl-C while landing: stop now
            raise

    def _landed(self, lk: _Link) -> bool:
        (_, _, z, _), info = self._telemetry(lk)
        return z <= LANDED_Z_M or bool(info & (BIT_LOCKED | BIT_CRASHED))

    def _do_disarm(self) -> None:
        if not self.cfg.arm:
            return
        links = self._reachable()
        # Disarming while the supervisor still counts the vehicle as flying (2 s after its motors
        # went to idle) locks it: wait for the supervisor's own verdict first.
        self._wait(lambda: all(not self._telemetry(lk)[1] & BIT_FLYING for lk in links), 4.0)
        links = [lk for lk in links if not self._telemetry(lk)[1] & BIT_FLYING]
        self._until(
            "disarm",
            links,
            lambda lk: lk.cf.supervisor.send_arming_request(False),
            lambda lk: not self._telemetry(lk)[1] & BIT_ARMED,
            0.3,
            2.0,
            "did not disarm (supervisor {state})",
        )
        self._may_spin = False

    def _stop_motors(self) -> None:
        for _ in range(3):  # no resend on udp://, and the radio may drop one: say it thrice
            for lk in self.links:
                if lk.cf is not None and lk.cf.link is not None:
                    lk.cf.supervisor.send_emergency_stop()
        self._streaming = False
        self._airborne = False

    def _do_emergency_stop(self, reason: str) -> None:
        # Never armed: the motors cannot run, and an emergency stop would lock a vehicle standing
        # on the floor until it is rebooted.
        if self._may_spin:
            self._stop_motors()
        self._streaming = False

    def _do_close(self) -> None:
        self._close_links()

    def _close_links(self) -> None:
        self._keepalive_stop.set()
        self.source.stop()
        threads = []
        for lk in self.links:
            if lk.cf is None:
                continue
            lk.closing = True
            t = threading.Thread(target=_close, args=(lk.cf,), name=f"cf-close-{lk.name}")
            t.daemon = True
            t.start()
            threads.append(t)
        for t in threads:
            t.join(timeout=3.0)


def _close(cf: Crazyflie) -> None:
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
